//! glTF / GLB: every primitive with node transforms applied, base-colour texture; the GLB
//! builder shared with the morph export.

use super::file::*;
use crate::geometry::mesh::{Mesh, Texture};
use glam::{Mat3, Mat4, Vec2, Vec3};
use std::io::Write;
use std::path::Path;

/// Read a glTF or GLB file. The gltf crate's validation can index out of bounds on some
/// malformed files (found by tests/fuzz.rs); such a panic becomes this file's parse error.
pub(super) fn read_gltf(path: &Path, format: Format, notes: &mut Vec<String>) -> Result<Mesh, MeshIoError> {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| read_gltf_checked(path, format, notes))) {
        Ok(result) => result,
        Err(_) => {
            Err(parse_err(path, format, "malformed glTF: the parser stopped on an inconsistent document".to_string()))
        }
    }
}

fn read_gltf_checked(path: &Path, format: Format, notes: &mut Vec<String>) -> Result<Mesh, MeshIoError> {
    let (doc, buffers, images) = ::gltf::import(path).map_err(|e| match e {
        ::gltf::Error::Io(source) => MeshIoError::Io { path: path.to_path_buf(), source },
        other => parse_err(path, format, other.to_string()),
    })?;
    let mut mesh = Mesh::default();
    let mut normals: Vec<Vec3> = Vec::new();
    let mut uvs: Vec<Vec2> = Vec::new();
    let mut colors: Vec<[f32; 3]> = Vec::new();
    let (mut all_normals, mut all_uvs, mut all_colors) = (true, true, true);
    let mut texture_index: Option<usize> = None;

    // Walk the default scene (or every scene) so node transforms are applied.
    let mut stack: Vec<(::gltf::Node, Mat4)> = Vec::new();
    let scenes: Vec<::gltf::Scene> = match doc.default_scene() {
        Some(s) => vec![s],
        None => doc.scenes().collect(),
    };
    for scene in &scenes {
        for node in scene.nodes() {
            stack.push((node, Mat4::IDENTITY));
        }
    }
    let mut visited_nodes = 0usize;
    while let Some((node, parent)) = stack.pop() {
        visited_nodes += 1;
        if visited_nodes > 1_000_000 {
            return Err(parse_err(path, format, "node hierarchy too deep or cyclic"));
        }
        let world = parent * Mat4::from_cols_array_2d(&node.transform().matrix());
        let normal_matrix = Mat3::from_mat4(world).inverse().transpose();
        let mirrored = Mat3::from_mat4(world).determinant() < 0.0;
        if let Some(gmesh) = node.mesh() {
            for prim in gmesh.primitives() {
                let mode = prim.mode();
                if !matches!(mode, ::gltf::mesh::Mode::Triangles | ::gltf::mesh::Mode::Points) {
                    notes.push(format!("skipped a primitive in mode {mode:?}"));
                    continue;
                }
                let reader = prim.reader(|b| buffers.get(b.index()).map(|d| &d.0[..]));
                let Some(pos) = reader.read_positions() else { continue };
                let base = mesh.positions.len() as u32;
                let pos: Vec<Vec3> = pos.map(|p| world.transform_point3(Vec3::from(p))).collect();
                let count = pos.len();
                mesh.positions.extend(pos);
                match reader.read_normals() {
                    Some(n) if all_normals => {
                        normals.extend(n.map(|v| (normal_matrix * Vec3::from(v)).normalize_or(Vec3::Z)))
                    }
                    _ => all_normals = false,
                }
                match reader.read_tex_coords(0) {
                    // glTF puts v = 0 at the top of the image; store OBJ's convention (bottom).
                    Some(t) if all_uvs => uvs.extend(t.into_f32().map(|[u, v]| Vec2::new(u, 1.0 - v))),
                    _ => all_uvs = false,
                }
                match reader.read_colors(0) {
                    Some(c) if all_colors => colors.extend(c.into_rgb_f32()),
                    _ => all_colors = false,
                }
                if mode == ::gltf::mesh::Mode::Triangles {
                    let indices: Vec<u32> = match reader.read_indices() {
                        Some(ix) => ix.into_u32().collect(),
                        None => (0..count as u32).collect(),
                    };
                    for tri in indices.chunks_exact(3) {
                        if tri.iter().any(|&i| i as usize >= count) {
                            return Err(parse_err(path, format, "an index points past the end of its vertex list"));
                        }
                        let mut f = [base + tri[0], base + tri[1], base + tri[2]];
                        if mirrored {
                            f.swap(1, 2);
                        }
                        mesh.faces.push(f);
                    }
                }
                if texture_index.is_none()
                    && let Some(info) = prim.material().pbr_metallic_roughness().base_color_texture()
                {
                    texture_index = Some(info.texture().source().index());
                }
            }
            if mesh.name.is_empty() {
                mesh.name = gmesh.name().unwrap_or("").to_string();
            }
        }
        for child in node.children() {
            stack.push((child, world));
        }
    }
    let n = mesh.positions.len();
    if all_normals && normals.len() == n && n > 0 {
        mesh.normals = Some(normals);
    }
    if all_uvs && uvs.len() == n && n > 0 {
        mesh.uvs = Some(uvs);
    }
    if all_colors && colors.len() == n && n > 0 {
        mesh.colors = Some(colors);
    }
    if let Some(idx) = texture_index
        && let Some(img) = images.get(idx)
    {
        match gltf_image_to_rgba(img) {
            Some(image) => mesh.texture = Some(Texture { source_path: None, image }),
            None => notes.push(format!("base-colour texture in format {:?} not supported", img.format)),
        }
    }
    Ok(mesh)
}

fn gltf_image_to_rgba(img: &::gltf::image::Data) -> Option<image::RgbaImage> {
    use ::gltf::image::Format as F;
    let (w, h) = (img.width, img.height);
    let px = &img.pixels;
    let rgba: Vec<u8> = match img.format {
        F::R8G8B8A8 => px.clone(),
        F::R8G8B8 => px.chunks_exact(3).flat_map(|c| [c[0], c[1], c[2], 255]).collect(),
        F::R8 => px.iter().flat_map(|&g| [g, g, g, 255]).collect(),
        F::R8G8 => px.chunks_exact(2).flat_map(|c| [c[0], c[0], c[0], c[1]]).collect(),
        _ => return None,
    };
    image::RgbaImage::from_raw(w, h, rgba)
}

/// Assembles a binary glTF: one buffer, views and accessors appended as data is added.
/// Kept separate from the mesh writer so later stages can add morph targets and animations.
pub struct GlbBuilder {
    pub bin: Vec<u8>,
    pub buffer_views: Vec<serde_json::Value>,
    pub accessors: Vec<serde_json::Value>,
    /// Other top-level entries (materials, textures, images, samplers), merged in by `finish`.
    pub top_level: serde_json::Map<String, serde_json::Value>,
}

impl Default for GlbBuilder {
    fn default() -> Self {
        Self::new()
    }
}

impl GlbBuilder {
    pub fn new() -> Self {
        GlbBuilder {
            bin: Vec::new(),
            buffer_views: Vec::new(),
            accessors: Vec::new(),
            top_level: serde_json::Map::new(),
        }
    }
    fn align(&mut self) {
        while !self.bin.len().is_multiple_of(4) {
            self.bin.push(0);
        }
    }
    /// Append raw bytes as a buffer view; returns its index.
    fn add_view(&mut self, bytes: &[u8], target: Option<u32>) -> usize {
        self.align();
        let offset = self.bin.len();
        self.bin.extend_from_slice(bytes);
        let mut v = serde_json::json!({ "buffer": 0, "byteOffset": offset, "byteLength": bytes.len() });
        if let Some(t) = target {
            v["target"] = t.into();
        }
        self.buffer_views.push(v);
        self.buffer_views.len() - 1
    }
    /// Append float vertex attributes (VEC2/VEC3/SCALAR by `components`) in a view targeted
    /// at ARRAY_BUFFER; returns the accessor index.
    pub fn add_f32(&mut self, data: &[f32], components: usize, with_bounds: bool) -> usize {
        self.add_f32_in_view(data, components, with_bounds, Some(34962))
    }
    /// Append float data that is not a vertex attribute (animation keyframes and values): its
    /// view has no target, as glTF requires for data a sampler reads.
    pub(crate) fn add_f32_untargeted(&mut self, data: &[f32], components: usize, with_bounds: bool) -> usize {
        self.add_f32_in_view(data, components, with_bounds, None)
    }
    fn add_f32_in_view(&mut self, data: &[f32], components: usize, with_bounds: bool, target: Option<u32>) -> usize {
        let view = self.add_view(bytemuck::cast_slice(data), target);
        let kind = match components {
            1 => "SCALAR",
            2 => "VEC2",
            3 => "VEC3",
            _ => "VEC4",
        };
        let mut acc = serde_json::json!({
            "bufferView": view, "componentType": 5126, "count": data.len() / components, "type": kind
        });
        if with_bounds && !data.is_empty() {
            let mut min = vec![f32::INFINITY; components];
            let mut max = vec![f32::NEG_INFINITY; components];
            for c in data.chunks_exact(components) {
                for k in 0..components {
                    min[k] = min[k].min(c[k]);
                    max[k] = max[k].max(c[k]);
                }
            }
            acc["min"] = serde_json::json!(min);
            acc["max"] = serde_json::json!(max);
        }
        self.accessors.push(acc);
        self.accessors.len() - 1
    }
    pub fn add_indices(&mut self, data: &[u32]) -> usize {
        let view = self.add_view(bytemuck::cast_slice(data), Some(34963));
        self.accessors.push(serde_json::json!({
            "bufferView": view, "componentType": 5125, "count": data.len(), "type": "SCALAR"
        }));
        self.accessors.len() - 1
    }
    /// Serialise with the given document (its `buffers`, `bufferViews`, `accessors` and the
    /// collected top-level entries are filled in).
    pub fn finish(mut self, mut doc: serde_json::Value) -> Vec<u8> {
        self.align();
        if let Some(d) = doc.as_object_mut() {
            d.extend(std::mem::take(&mut self.top_level));
        }
        doc["buffers"] = serde_json::json!([{ "byteLength": self.bin.len() }]);
        doc["bufferViews"] = serde_json::Value::Array(self.buffer_views);
        doc["accessors"] = serde_json::Value::Array(self.accessors);
        let mut json = serde_json::to_vec(&doc).unwrap_or_default();
        while !json.len().is_multiple_of(4) {
            json.push(b' ');
        }
        let total = 12 + 8 + json.len() + 8 + self.bin.len();
        let mut out = Vec::with_capacity(total);
        out.extend_from_slice(b"glTF");
        out.extend_from_slice(&2u32.to_le_bytes());
        out.extend_from_slice(&(total as u32).to_le_bytes());
        out.extend_from_slice(&(json.len() as u32).to_le_bytes());
        out.extend_from_slice(b"JSON");
        out.extend_from_slice(&json);
        out.extend_from_slice(&(self.bin.len() as u32).to_le_bytes());
        out.extend_from_slice(b"BIN\0");
        out.extend_from_slice(&self.bin);
        out
    }
}

/// The glTF primitive of a mesh, written into `builder` with its material (and texture, image
/// and sampler, which go into the builder's top-level entries). Returns the primitive JSON.
pub fn gltf_primitive(mesh: &Mesh, builder: &mut GlbBuilder) -> serde_json::Value {
    let flat = |v: &[Vec3]| v.iter().flat_map(|p| p.to_array()).collect::<Vec<f32>>();
    let pos = builder.add_f32(&flat(&mesh.positions), 3, true);
    let mut attributes = serde_json::json!({ "POSITION": pos });
    if let Some(n) = &mesh.normals {
        attributes["NORMAL"] = builder.add_f32(&flat(n), 3, false).into();
    }
    if let Some(uv) = &mesh.uvs {
        let data: Vec<f32> = uv.iter().flat_map(|t| [t.x, 1.0 - t.y]).collect();
        attributes["TEXCOORD_0"] = builder.add_f32(&data, 2, false).into();
    }
    if let Some(c) = &mesh.colors {
        let data: Vec<f32> = c.iter().flatten().copied().collect();
        attributes["COLOR_0"] = builder.add_f32(&data, 3, false).into();
    }
    let mut prim = serde_json::json!({ "attributes": attributes, "material": 0 });
    if mesh.faces.is_empty() {
        prim["mode"] = 0.into();
    } else {
        let idx: Vec<u32> = mesh.faces.iter().flatten().copied().collect();
        prim["indices"] = builder.add_indices(&idx).into();
        prim["mode"] = 4.into();
    }
    let mut pbr =
        serde_json::json!({ "baseColorFactor": [1.0, 1.0, 1.0, 1.0], "metallicFactor": 0.0, "roughnessFactor": 1.0 });
    if let Some(tex) = &mesh.texture {
        let mut png = Vec::new();
        if tex.image.write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png).is_ok() {
            let view = builder.add_view(&png, None);
            pbr["baseColorTexture"] = serde_json::json!({ "index": 0 });
            let top = &mut builder.top_level;
            top.insert("images".into(), serde_json::json!([{ "bufferView": view, "mimeType": "image/png" }]));
            top.insert("textures".into(), serde_json::json!([{ "source": 0, "sampler": 0 }]));
            top.insert("samplers".into(), serde_json::json!([{ "magFilter": 9729, "minFilter": 9987 }]));
        }
    }
    let material = serde_json::json!({ "pbrMetallicRoughness": pbr, "doubleSided": true });
    builder.top_level.insert("materials".into(), serde_json::json!([material]));
    prim
}

pub(super) fn write_glb(mesh: &Mesh, path: &Path) -> Result<(), MeshIoError> {
    let mut builder = GlbBuilder::new();
    let prim = gltf_primitive(mesh, &mut builder);
    let doc = serde_json::json!({
        "asset": { "version": "2.0", "generator": "SRIF Studio" },
        "scene": 0,
        "scenes": [{ "nodes": [0] }],
        "nodes": [{ "mesh": 0, "name": mesh.name }],
        "meshes": [{ "name": mesh.name, "primitives": [prim] }],
    });
    let bytes = builder.finish(doc);
    atomic_write(path, |w| w.write_all(&bytes)).map_err(io_err(path))
}
