//! Point tracks: the [`Tracker`] contract, exact tracks from the simulator's state, and
//! query-point sampling on a first frame.
//!
//! Pixel coordinates put the centre of pixel (column i, row j) at (i, j); tracks are
//! `T x N x 2` in pixels with a `T x N` visibility mask.

use serde::{Deserialize, Serialize};

use crate::render::{DepthSeg, Frame};
use crate::rng::SimRng;

/// Per-frame simulator state behind a video (generated or recorded), for exact point tracks.
#[derive(Debug, Clone, PartialEq)]
pub struct SimTruth {
    /// Camera position per frame.
    pub camera_pos: Vec<[f64; 3]>,
    /// Camera rotation per frame (row-major; columns right, up, backwards).
    pub camera_xmat: Vec<[f64; 9]>,
    /// Vertical field of view, degrees.
    pub fovy_deg: f64,
    /// Body positions per frame, indexed by body id.
    pub body_pos: Vec<Vec<[f64; 3]>>,
    /// Body rotations per frame (row-major).
    pub body_xmat: Vec<Vec<[f64; 9]>>,
    /// Depth and geom ids per frame.
    pub depth_seg: Vec<DepthSeg>,
    /// The body of each geom.
    pub geom_body: Vec<usize>,
    /// The body of the task's manipulated object, if it has one.
    pub target_body: Option<usize>,
    /// Image width.
    pub width: u32,
    /// Image height.
    pub height: u32,
}

/// Errors from tracking.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum TrackError {
    /// The video has no frames.
    #[error("the video has no frames; a tracker needs at least one")]
    NoFrames,
    /// Frames of different sizes.
    #[error("frame {index} is {got_w}x{got_h}, but the first frame is {w}x{h}; every frame must have one size")]
    SizeMismatch {
        /// Which frame.
        index: usize,
        /// Its width.
        got_w: u32,
        /// Its height.
        got_h: u32,
        /// The first frame's width.
        w: u32,
        /// The first frame's height.
        h: u32,
    },
    /// A query point outside the first frame.
    #[error("query point {index} at ({x}, {y}) lies outside the {w}x{h} first frame")]
    QueryOutside {
        /// Which query.
        index: usize,
        /// Its column.
        x: f32,
        /// Its row.
        y: f32,
        /// Image width.
        w: u32,
        /// Image height.
        h: u32,
    },
    /// Simulator state that does not match the video.
    #[error("the simulator state has {truth} frames but the video {video}")]
    TruthMismatch {
        /// Frames of state.
        truth: usize,
        /// Frames of video.
        video: usize,
    },
}

/// Tracks of N points over T frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Tracks {
    /// Frames.
    pub frames: usize,
    /// Points.
    pub points: usize,
    /// Positions, `frames * points`, row-major by frame.
    pub xy: Vec<[f32; 2]>,
    /// Visibility, same layout.
    pub visible: Vec<bool>,
}

impl Tracks {
    /// Position and visibility of point `n` at frame `t`.
    pub fn at(&self, t: usize, n: usize) -> Option<([f32; 2], bool)> {
        if t >= self.frames || n >= self.points {
            return None;
        }
        let i = t * self.points + n;
        Some((self.xy[i], self.visible[i]))
    }
}

/// A point tracker: a video and query points of its first frame in, tracks out.
pub trait Tracker {
    /// Tracks `queries` (pixels of the first frame) through `frames`.
    fn track(&self, frames: &[Frame], queries: &[[f32; 2]]) -> Result<Tracks, TrackError>;
}

/// Checks a video and its queries.
pub fn check_input(frames: &[Frame], queries: &[[f32; 2]]) -> Result<(u32, u32), TrackError> {
    let Some(first) = frames.first() else { return Err(TrackError::NoFrames) };
    let (w, h) = (first.width, first.height);
    for (index, f) in frames.iter().enumerate() {
        if f.width != w || f.height != h || f.rgb.len() != (w * h * 3) as usize {
            return Err(TrackError::SizeMismatch { index, got_w: f.width, got_h: f.height, w, h });
        }
    }
    for (index, q) in queries.iter().enumerate() {
        let inside = q[0] >= 0.0 && q[1] >= 0.0 && q[0] <= (w - 1) as f32 && q[1] <= (h - 1) as f32;
        if !inside || !q[0].is_finite() || !q[1].is_finite() {
            return Err(TrackError::QueryOutside { index, x: q[0], y: q[1], w, h });
        }
    }
    Ok((w, h))
}

fn focal(fovy_deg: f64, height: u32) -> f64 {
    f64::from(height) / 2.0 / (fovy_deg.to_radians() / 2.0).tan()
}

/// Camera-frame coordinates (x right, y up, z backwards) of a world point.
fn to_camera(cam: [f64; 3], r: &[f64; 9], p: [f64; 3]) -> [f64; 3] {
    let d = [p[0] - cam[0], p[1] - cam[1], p[2] - cam[2]];
    [0, 1, 2].map(|j| d[0] * r[j] + d[1] * r[3 + j] + d[2] * r[6 + j])
}

/// Projects a world point; returns pixel coordinates and the depth along the axis.
pub fn project(cam: [f64; 3], r: &[f64; 9], fovy_deg: f64, w: u32, h: u32, p: [f64; 3]) -> ([f64; 2], f64) {
    let q = to_camera(cam, r, p);
    let f = focal(fovy_deg, h);
    let z = -q[2];
    let u = f64::from(w) / 2.0 - 0.5 + f * q[0] / z;
    let v = f64::from(h) / 2.0 - 0.5 - f * q[1] / z;
    ([u, v], z)
}

/// Back-projects a pixel with its depth into the world.
pub fn unproject(cam: [f64; 3], r: &[f64; 9], fovy_deg: f64, w: u32, h: u32, px: [f64; 2], depth: f64) -> [f64; 3] {
    let f = focal(fovy_deg, h);
    let x = (px[0] - (f64::from(w) / 2.0 - 0.5)) / f * depth;
    let y = -(px[1] - (f64::from(h) / 2.0 - 0.5)) / f * depth;
    let c = [x, y, -depth];
    [0, 1, 2].map(|i| cam[i] + r[3 * i] * c[0] + r[3 * i + 1] * c[1] + r[3 * i + 2] * c[2])
}

/// Exact tracks from the simulator state behind a video: each query's surface point is
/// attached to the body its pixel shows in the first frame, carried with that body's pose,
/// projected with each frame's camera, and visible when nothing renders in front of it.
pub fn exact_tracks(truth: &SimTruth, queries: &[[f32; 2]]) -> Result<Tracks, TrackError> {
    let t_len = truth.depth_seg.len();
    if t_len == 0 {
        return Err(TrackError::NoFrames);
    }
    if truth.body_pos.len() != t_len || truth.camera_pos.len() != t_len {
        return Err(TrackError::TruthMismatch { truth: truth.body_pos.len(), video: t_len });
    }
    let (w, h) = (truth.width, truth.height);
    let first = &truth.depth_seg[0];
    let mut anchors = Vec::with_capacity(queries.len());
    for (index, q) in queries.iter().enumerate() {
        let (u, v) = (q[0].round(), q[1].round());
        if !(u >= 0.0 && v >= 0.0 && (u as u32) < w && (v as u32) < h) {
            return Err(TrackError::QueryOutside { index, x: q[0], y: q[1], w, h });
        }
        let i = (v as u32 * w + u as u32) as usize;
        let depth = f64::from(first.depth_m[i]);
        let world = unproject(
            truth.camera_pos[0],
            &truth.camera_xmat[0],
            truth.fovy_deg,
            w,
            h,
            [f64::from(q[0]), f64::from(q[1])],
            depth,
        );
        let body = usize::try_from(first.geom[i]).ok().and_then(|g| truth.geom_body.get(g).copied()).unwrap_or(0);
        let (bp, bm) = (truth.body_pos[0][body], truth.body_xmat[0][body]);
        let d = [world[0] - bp[0], world[1] - bp[1], world[2] - bp[2]];
        let local = [0, 1, 2].map(|j| d[0] * bm[j] + d[1] * bm[3 + j] + d[2] * bm[6 + j]);
        anchors.push((body, local));
    }
    let mut xy = Vec::with_capacity(t_len * queries.len());
    let mut visible = Vec::with_capacity(t_len * queries.len());
    for t in 0..t_len {
        let ds: &DepthSeg = &truth.depth_seg[t];
        for &(body, l) in &anchors {
            let (p, m) = (truth.body_pos[t][body], truth.body_xmat[t][body]);
            let world = [0, 1, 2].map(|i| p[i] + m[3 * i] * l[0] + m[3 * i + 1] * l[1] + m[3 * i + 2] * l[2]);
            let (uv, z) = project(truth.camera_pos[t], &truth.camera_xmat[t], truth.fovy_deg, w, h, world);
            let (ui, vi) = (uv[0].round(), uv[1].round());
            let inside = ui >= 0.0 && vi >= 0.0 && (ui as u32) < w && (vi as u32) < h && z > 0.0;
            let seen = inside && {
                let rendered = f64::from(ds.depth_m[(vi as u32 * w + ui as u32) as usize]);
                z <= rendered + 0.015 + 0.02 * rendered
            };
            xy.push([uv[0] as f32, uv[1] as f32]);
            visible.push(seen);
        }
    }
    Ok(Tracks { frames: t_len, points: queries.len(), xy, visible })
}

impl SimTruth {
    /// An empty record for the scene of `env`, for images of `width` x `height`.
    pub fn for_env(env: &crate::env::Env, width: u32, height: u32) -> Self {
        SimTruth {
            camera_pos: Vec::new(),
            camera_xmat: Vec::new(),
            fovy_deg: crate::scene::CAMERA_FOVY_DEG,
            body_pos: Vec::new(),
            body_xmat: Vec::new(),
            depth_seg: Vec::new(),
            geom_body: env.model().geom_bodyid().iter().map(|&b| b as usize).collect(),
            target_body: env.target_body(),
            width,
            height,
        }
    }

    /// Appends the state behind one frame: what the renderer saw and from where.
    pub fn push(&mut self, env: &crate::env::Env, seen: DepthSeg, camera: ([f64; 3], [f64; 9])) {
        self.depth_seg.push(seen);
        self.camera_pos.push(camera.0);
        self.camera_xmat.push(camera.1);
        self.body_pos.push(env.data().xpos().to_vec());
        self.body_xmat.push(env.data().xmat().to_vec());
    }

    /// The geoms of the manipulated object.
    pub fn target_geoms(&self) -> Vec<usize> {
        let Some(b) = self.target_body else { return Vec::new() };
        (0..self.geom_body.len()).filter(|&g| self.geom_body[g] == b).collect()
    }
}

/// Samples `n` query points of a first frame: a share `on_share` on the pixels of the
/// geoms `on` (the manipulated object, say), the rest uniformly over the image.
pub fn sample_queries(
    first: &DepthSeg,
    width: u32,
    height: u32,
    on: &[usize],
    on_share: f64,
    n: usize,
    rng: &mut SimRng,
) -> Vec<[f32; 2]> {
    let mask: Vec<usize> = first
        .geom
        .iter()
        .enumerate()
        .filter(|(_, g)| usize::try_from(**g).map(|g| on.contains(&g)).unwrap_or(false))
        .map(|(i, _)| i)
        .collect();
    let n_on = if mask.is_empty() { 0 } else { ((n as f64) * on_share).round() as usize };
    let mut out = Vec::with_capacity(n);
    for k in 0..n {
        let i = if k < n_on { mask[rng.index(mask.len())] } else { rng.index((width * height) as usize) };
        out.push([(i as u32 % width) as f32, (i as u32 / width) as f32]);
    }
    out
}

/// Median and 90th percentile of the pixel error of `tracks` against `reference`, over the
/// samples after the first frame that are visible in both and whose reference point has
/// moved at least `min_motion_px` from its start; also the share of such reference-visible
/// samples the tracker kept.
pub fn track_error(tracks: &Tracks, reference: &Tracks, min_motion_px: f32) -> Option<(f64, f64, f64)> {
    let mut errs = Vec::new();
    let mut ref_visible = 0usize;
    for t in 1..tracks.frames.min(reference.frames) {
        for n in 0..tracks.points.min(reference.points) {
            let (Some((a, va)), Some((b, vb)), Some((b0, _))) =
                (tracks.at(t, n), reference.at(t, n), reference.at(0, n))
            else {
                continue;
            };
            if vb && (b[0] - b0[0]).hypot(b[1] - b0[1]) >= min_motion_px {
                ref_visible += 1;
                if va {
                    errs.push(f64::from(a[0] - b[0]).hypot(f64::from(a[1] - b[1])));
                }
            }
        }
    }
    if errs.is_empty() {
        return None;
    }
    errs.sort_by(f64::total_cmp);
    let q = |p: f64| errs[((errs.len() - 1) as f64 * p).round() as usize];
    Some((q(0.5), q(0.9), errs.len() as f64 / ref_visible.max(1) as f64))
}
