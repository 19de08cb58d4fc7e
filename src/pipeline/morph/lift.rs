//! Correspondence lifted from the views' 2-D flows to 3-D (issue #26).
//!
//! The semantic signal of the classical morph is its dense flow between the two renders of each
//! view: a pixel of the source's render goes to a pixel of the target's. Both renders come with
//! depth, so each view turns its flow into 3-D pairs: a source vertex the view sees goes to the
//! target surface point seen at the pixel its flow lands on. One view alone is often wrong (the
//! far legs hide behind the near ones, a silhouette slides along itself), but the views see the
//! shapes from 16 directions: a vertex whose views agree on one target point is a match, and how
//! many views agree is its confidence. This skips the splat fit, whose warp carries the same
//! flows into 3-D only where the fit reproduces every frame.

use super::classical::pair_flows;
use super::flow2d::{FlowField, FlowParams};
use crate::geometry::sampling::spread_snapped_pairs;
use crate::geometry::spatial::PointIndex;
use crate::pipeline::views::ViewsResult;
use glam::Vec3;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use std::sync::atomic::AtomicBool;

/// How views are turned into matches.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LiftSettings {
    /// Views that must see a vertex and agree on its match.
    pub min_views: usize,
    /// Views' candidates within this distance (unit-sphere units) of their medoid agree.
    pub agreement: f32,
    /// Of the views that see a vertex, at least this share must agree.
    pub min_share: f32,
    /// A vertex is seen by a view when it lies within this distance of the view's depth map.
    pub visibility: f32,
    /// A view's flow at a vertex counts when the target's flow back from where it lands misses
    /// home by at most this many pixels (plus a tenth of the flow's length); 0: the morph's own
    /// one-pixel check instead.
    pub round_trip_px: f32,
    /// Keep a match only when the target vertex nearest it, lifted back to the source the same
    /// way, lands within this distance of the source vertex (a cycle-consistency check; 0: off).
    /// Left out of the settings' record when off, so keys made before it stay current.
    #[serde(skip_serializing_if = "is_off")]
    pub cycle: f32,
}

fn is_off(v: &f32) -> bool {
    *v == 0.0
}

impl Default for LiftSettings {
    fn default() -> Self {
        LiftSettings { min_views: 3, agreement: 0.15, min_share: 0.5, visibility: 0.02, round_trip_px: 3.0, cycle: 0.0 }
    }
}

impl crate::pipeline::settings::Describe for LiftSettings {
    const SETTINGS: &'static [crate::pipeline::settings::Setting<Self>] = {
        use crate::pipeline::settings::{Setting, SettingInfo, setting};
        &[
            setting!(
                SettingInfo::count("min views", "Views that must see a vertex and agree on its match", 1.0, 32.0),
                min_views as usize
            ),
            setting!(
                SettingInfo::real("agreement", "Distance of a view's candidate to the medoid that agrees", 0.0, 2.0),
                agreement as f32
            ),
            setting!(
                SettingInfo::real("min share", "Share of the seeing views that must agree", 0.0, 1.0),
                min_share as f32
            ),
            setting!(
                SettingInfo::real(
                    "visibility",
                    "Distance to a view's depth map within which it sees a vertex",
                    0.0,
                    1.0
                ),
                visibility as f32
            ),
            setting!(
                SettingInfo::real("cycle", "Distance the match lifted back may land from home (0: off)", 0.0, 2.0),
                cycle as f32
            ),
            setting!(
                SettingInfo::real(
                    "round trip",
                    "Pixels the flow back may miss home by (0: the morph's check)",
                    0.0,
                    1000.0
                ),
                round_trip_px as f32
            ),
        ]
    };
}

/// One view's flow from the source's render to the target's, and where its forward-backward
/// check failed (those pixels' flow was filled in from their neighbours: not evidence).
pub struct ViewFlow {
    pub flow: FlowField,
    pub inconsistent: Vec<bool>,
    /// The target's flow back to the source, and where its check failed.
    pub back: FlowField,
    pub inconsistent_back: Vec<bool>,
}

impl ViewFlow {
    /// The same view's flows with the shapes' roles exchanged (target -> source).
    fn reversed(&self) -> ViewFlow {
        ViewFlow {
            flow: self.back.clone(),
            inconsistent: self.inconsistent_back.clone(),
            back: self.flow.clone(),
            inconsistent_back: self.inconsistent.clone(),
        }
    }
}

/// A source vertex's match: the target point its agreeing views give (their mean).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LiftedMatch {
    pub target: Vec3,
    /// Views that see the vertex and give a target point.
    pub views_seeing: usize,
    /// Of those, the ones within `agreement` of the medoid.
    pub views_agreeing: usize,
    /// Mean distance of the agreeing views' points from their mean.
    pub spread: f32,
}

/// Every view's source -> target flow, as the classical morpher estimates it; None when
/// cancelled.
pub fn view_flows(views: &ViewsResult, params: &FlowParams, cancel: &AtomicBool) -> Option<Vec<ViewFlow>> {
    let n = views.cameras.len().min(views.source.color.len()).min(views.target.color.len());
    (0..n)
        .into_par_iter()
        .map(|v| {
            let flows = pair_flows(&views.source.color[v], &views.target.color[v], params, cancel)?;
            Some(ViewFlow {
                flow: flows.ab,
                inconsistent: flows.bad_ab,
                back: flows.ba,
                inconsistent_back: flows.bad_ba,
            })
        })
        .collect()
}

/// The depth at the pixel nearest (x, y) (pixel centres at +0.5) that has a surface, searching
/// up to two pixels out (a flow may land just past the silhouette); with that pixel's centre.
fn surface_near(depth: &[f32], w: usize, h: usize, x: f32, y: f32) -> Option<(f32, f32, f32)> {
    let (cx, cy) = (x.floor() as i64, y.floor() as i64);
    let mut best: Option<(f32, f32, f32, f32)> = None;
    for dy in -2..=2i64 {
        for dx in -2..=2i64 {
            let (px, py) = (cx + dx, cy + dy);
            if px < 0 || py < 0 || px >= w as i64 || py >= h as i64 {
                continue;
            }
            let d = depth[py as usize * w + px as usize];
            if d <= 0.0 {
                continue;
            }
            let (mx, my) = (px as f32 + 0.5, py as f32 + 0.5);
            let r2 = (mx - x).powi(2) + (my - y).powi(2);
            if best.is_none_or(|b| r2 < b.0) {
                best = Some((r2, mx, my, d));
            }
        }
    }
    best.map(|(_, mx, my, d)| (mx, my, d))
}

/// The target points the views give one source point: one per view that sees it, whose flow
/// there passed its consistency check and lands on the target's surface.
fn candidates(views: &ViewsResult, flows: &[ViewFlow], p: Vec3, settings: &LiftSettings) -> Vec<Vec3> {
    let mut out = Vec::new();
    for (v, (cam, vf)) in views.cameras.iter().zip(flows).enumerate() {
        let (w, h) = (cam.width as usize, cam.height as usize);
        let (x, y, z) = cam.project(p);
        if z <= 0.0 || x < 0.0 || y < 0.0 || x >= w as f32 || y >= h as f32 {
            continue;
        }
        let i = y as usize * w + x as usize;
        let (Some(&d), Some(&bad)) = (views.source.depth.get(v).and_then(|d| d.get(i)), vf.inconsistent.get(i)) else {
            continue;
        };
        if d <= 0.0 || (z - d).abs() > settings.visibility || (bad && settings.round_trip_px <= 0.0) {
            continue;
        }
        let (u, dv) = vf.flow.sample(x - 0.5, y - 0.5);
        if settings.round_trip_px > 0.0 {
            // There and back again: the target's flow at the landing point should bring it home.
            let (bu, bv) = vf.back.sample(x + u - 0.5, y + dv - 0.5);
            let miss = ((u + bu).powi(2) + (dv + bv).powi(2)).sqrt();
            if miss > settings.round_trip_px + 0.1 * (u * u + dv * dv).sqrt() {
                continue;
            }
        }
        let Some(target_depth) = views.target.depth.get(v) else { continue };
        if let Some((tx, ty, td)) = surface_near(target_depth, w, h, x + u, y + dv) {
            out.push(cam.unproject(tx, ty, td));
        }
    }
    out
}

/// The views' consensus on a set of candidate points: their medoid's agreeing neighbours.
fn consensus(points: &[Vec3], settings: &LiftSettings) -> Option<LiftedMatch> {
    if points.len() < settings.min_views.max(1) {
        return None;
    }
    let medoid = points
        .iter()
        .map(|&a| (points.iter().map(|&b| a.distance(b)).sum::<f32>(), a))
        .min_by(|x, y| x.0.total_cmp(&y.0))
        .map(|(_, a)| a)?;
    let agreeing: Vec<Vec3> = points.iter().copied().filter(|p| p.distance(medoid) <= settings.agreement).collect();
    let share = agreeing.len() as f32 / points.len() as f32;
    if agreeing.len() < settings.min_views || share < settings.min_share {
        return None;
    }
    let mean = agreeing.iter().copied().sum::<Vec3>() / agreeing.len() as f32;
    let spread = agreeing.iter().map(|p| p.distance(mean)).sum::<f32>() / agreeing.len() as f32;
    Some(LiftedMatch { target: mean, views_seeing: points.len(), views_agreeing: agreeing.len(), spread })
}

/// Each source point's match (None where too few views see it or they disagree). `source` is
/// in the views' frame (the normalised source), and so are the matches (the aligned target).
pub fn lift_matches(
    views: &ViewsResult,
    flows: &[ViewFlow],
    source: &[Vec3],
    settings: &LiftSettings,
) -> Vec<Option<LiftedMatch>> {
    source.par_iter().map(|&p| consensus(&candidates(views, flows, p, settings), settings)).collect()
}

/// What a views result gives a source.
pub(crate) struct ViewsLift {
    /// Every source vertex's match, or None.
    pub matches: Vec<Option<LiftedMatch>>,
    /// The landmarks taken from them ([`lifted_landmarks`]).
    pub landmarks: Vec<(usize, Vec3)>,
}

/// Every source vertex's match from a views result, and `count` of them as landmarks; None when
/// cancelled. `source` in the views' frame, `target` the aligned target as rendered.
pub(crate) fn lift_from_views(
    views: &ViewsResult,
    source: &[Vec3],
    target: &[Vec3],
    count: usize,
    settings: &LiftSettings,
    cancel: &AtomicBool,
) -> Option<ViewsLift> {
    let flows = view_flows(views, &FlowParams::default(), cancel)?;
    let mut matches = lift_matches(views, &flows, source, settings);
    if settings.cycle > 0.0 {
        keep_cycle_consistent(&mut matches, views, &flows, source, target, settings);
    }
    let landmarks = lifted_landmarks(&matches, source, target, count);
    Some(ViewsLift { matches, landmarks })
}

/// Drop every match whose nearest target vertex, lifted back through the same views with the
/// shapes' roles exchanged, does not come home within `settings.cycle`: a wrong match seldom
/// has a right one pointing back at it.
pub fn keep_cycle_consistent(
    matches: &mut [Option<LiftedMatch>],
    views: &ViewsResult,
    flows: &[ViewFlow],
    source: &[Vec3],
    target: &[Vec3],
    settings: &LiftSettings,
) {
    let reversed_views = ViewsResult { source: views.target.clone(), target: views.source.clone(), ..views.clone() };
    let reversed_flows: Vec<ViewFlow> = flows.iter().map(ViewFlow::reversed).collect();
    let back = lift_matches(&reversed_views, &reversed_flows, target, settings);
    let Some(index) = crate::geometry::spatial::PointIndex::new(target) else { return };
    for (i, m) in matches.iter_mut().enumerate() {
        let Some(found) = m else { continue };
        let (j, _) = index.nearest(found.target);
        let home = back.get(j).copied().flatten().map(|b| b.target);
        if !home.zip(source.get(i)).is_some_and(|(h, &p)| h.distance(p) <= settings.cycle) {
            *m = None;
        }
    }
}

/// The matched vertices, each with its match.
fn matched_ends(matches: &[Option<LiftedMatch>], source: &[Vec3]) -> Vec<(usize, Vec3)> {
    matches.iter().take(source.len()).enumerate().filter_map(|(i, m)| m.map(|m| (i, m.target))).collect()
}

/// `count` matched source vertices spread by farthest point sampling over the matched ones,
/// each with the target vertex nearest its match: soft landmarks for the flow and refinement.
pub fn lifted_landmarks(
    matches: &[Option<LiftedMatch>],
    source: &[Vec3],
    target: &[Vec3],
    count: usize,
) -> Vec<(usize, Vec3)> {
    spread_snapped_pairs(source, &matched_ends(matches, source), target, count)
}

/// A dense map from the matches alone: a matched vertex goes to the target vertex nearest its
/// match, an unmatched one to where its nearest matched neighbour (on the source) goes. None
/// when nothing matched.
pub(crate) fn lifted_map(matches: &[Option<LiftedMatch>], source: &[Vec3], target: &[Vec3]) -> Option<Vec<usize>> {
    let target_index = PointIndex::new(target)?;
    let ends = matched_ends(matches, source);
    let matched_points: Vec<Vec3> = ends.iter().map(|&(i, _)| source[i]).collect();
    let matched_index = PointIndex::new(&matched_points)?;
    let of_matched: Vec<usize> = ends.iter().map(|&(_, end)| target_index.nearest(end).0).collect();
    Some(source.iter().map(|&p| of_matched[matched_index.nearest(p).0]).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn consensus_takes_the_agreeing_views_and_refuses_a_split() {
        let settings = LiftSettings::default();
        let near = [Vec3::new(0.5, 0.0, 0.0), Vec3::new(0.52, 0.0, 0.0), Vec3::new(0.5, 0.03, 0.0)];
        // One view (the far legs behind the near ones) lands elsewhere: outvoted.
        let with_outlier = [near.as_slice(), &[Vec3::new(-0.6, 0.2, 0.0)]].concat();
        let m = consensus(&with_outlier, &settings).expect("three of four agree");
        assert_eq!((m.views_seeing, m.views_agreeing), (4, 3));
        assert!(m.target.distance(Vec3::new(0.507, 0.01, 0.0)) < 1e-3, "the agreeing views' mean: {:?}", m.target);
        // Too few views, or views split half and half across the shape: no match.
        assert!(consensus(&near[..2], &settings).is_none());
        let split: Vec<Vec3> = near.iter().flat_map(|&p| [p, p - Vec3::new(1.0, 0.0, 0.0)]).collect();
        let split = [split.as_slice(), &[Vec3::new(0.0, 0.9, 0.0)]].concat();
        assert!(consensus(&split, &settings).is_none(), "3 of 7 agree: below the share");
    }

    #[test]
    fn a_flow_landing_just_past_the_silhouette_takes_the_nearest_surface_pixel() {
        let (w, h) = (8, 8);
        let mut depth = vec![0.0; w * h];
        depth[3 * w + 4] = 2.5;
        assert_eq!(surface_near(&depth, w, h, 4.5, 3.5), Some((4.5, 3.5, 2.5)));
        assert_eq!(surface_near(&depth, w, h, 6.2, 4.9), Some((4.5, 3.5, 2.5)), "two pixels out");
        assert_eq!(surface_near(&depth, w, h, 7.9, 7.9), None, "too far from any surface");
        assert_eq!(surface_near(&depth, w, h, -30.0, 3.5), None);
    }
}
