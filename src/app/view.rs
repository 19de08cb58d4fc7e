//! How the 3D view is set up (layout, shading, colours), as plain data without egui or wgpu:
//! the document and sessions hold it, the viewport draws it.

use serde::{Deserialize, Serialize};

/// Source and target next to each other, or the target over the source.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default, clap::ValueEnum)]
pub enum Layout {
    #[default]
    SideBySide,
    Overlay,
}

/// Shading as offered in the UI (points are a way of drawing, not a colouring, to the
/// renderer; to a user they are one more mode).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default, clap::ValueEnum)]
pub enum ViewShading {
    #[default]
    Lit,
    Flat,
    Height,
    Normals,
    Points,
    /// The source's texture (or a checkerboard on principal-axis UVs), and on the target the
    /// same texture pulled back through the target-to-source map.
    TextureTransfer,
    /// A colour per source position, pulled back onto the target the same way.
    PositionTransfer,
    /// Per-vertex error against a loaded ground-truth map, with a colour bar.
    #[value(name = "gt-error")]
    GroundTruthError,
}

impl ViewShading {
    pub const ALL: [ViewShading; 8] = [
        ViewShading::Lit,
        ViewShading::Flat,
        ViewShading::Height,
        ViewShading::Normals,
        ViewShading::Points,
        ViewShading::TextureTransfer,
        ViewShading::PositionTransfer,
        ViewShading::GroundTruthError,
    ];
    pub fn label(self) -> &'static str {
        match self {
            ViewShading::Lit => "Lit",
            ViewShading::Flat => "Flat",
            ViewShading::Height => "Height (z)",
            ViewShading::Normals => "Normals",
            ViewShading::Points => "Points",
            ViewShading::TextureTransfer => "Texture transfer",
            ViewShading::PositionTransfer => "Position colours transfer",
            ViewShading::GroundTruthError => "Error vs ground truth",
        }
    }
    /// Modes whose colours come from the correspondence, not from the shape alone.
    pub(crate) fn is_transfer(self) -> bool {
        matches!(self, ViewShading::TextureTransfer | ViewShading::PositionTransfer | ViewShading::GroundTruthError)
    }
}

/// Where the surface colour comes from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Surface {
    /// The role's tint (source orange, target blue).
    #[default]
    Role,
    /// Vertex colours carry UVs: a checkerboard per fragment.
    Checker,
    /// Vertex colours carry UVs: the uploaded texture.
    Textured,
    /// Vertex colours as they are.
    Colors,
}

/// How the viewport draws things; saved with the app state.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ViewSettings {
    pub layout: Layout,
    pub shading: ViewShading,
    pub wireframe: bool,
    pub target_opacity: f32,
    pub point_radius_px: f32,
}

impl Default for ViewSettings {
    fn default() -> Self {
        ViewSettings {
            layout: Layout::SideBySide,
            shading: ViewShading::Lit,
            wireframe: false,
            target_opacity: 0.5,
            point_radius_px: 2.5,
        }
    }
}

pub const SOURCE_TINT: [f32; 3] = [0.96, 0.74, 0.42];
pub const TARGET_TINT: [f32; 3] = [0.45, 0.68, 0.96];
pub const BACKGROUND: [f64; 4] = [0.055, 0.06, 0.075, 1.0];

/// The error colour map: turbo from its blue on, so that zero error stays visible against the
/// dark background (turbo starts near black).
pub(crate) fn error_rgb(t: f32) -> [u8; 3] {
    turbo_rgb(0.18 + 0.82 * t.clamp(0.0, 1.0))
}

/// CPU copy of the shader's turbo map, for the colour bar.
pub(crate) fn turbo_rgb(t: f32) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0);
    let (t2, t3) = (t * t, t * t * t);
    let (t4, t5) = (t2 * t2, t2 * t3);
    let r = 0.135_721_38 + 4.615_392_6 * t - 42.660_324 * t2 + 132.131_08 * t3 - 152.942_4 * t4 + 59.286_38 * t5;
    let g = 0.091_402_61 + 2.194_188_4 * t + 4.842_966_6 * t2 - 14.185_033 * t3 + 4.277_298_6 * t4 + 2.829_566 * t5;
    let b = 0.106_673_3 + 12.641_946 * t - 60.582_05 * t2 + 110.362_77 * t3 - 89.903_11 * t4 + 27.348_25 * t5;
    let q = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    [q(r), q(g), q(b)]
}
