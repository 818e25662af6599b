//! Point tracks: the [`Tracker`] contract, exact tracks from the simulator's state, and
//! query-point sampling (on a first frame, or on the human hand where a video shows it).
//!
//! Pixel coordinates put the centre of pixel (column i, row j) at (i, j); tracks are
//! `T x N x 2` in pixels with a `T x N` visibility mask. A query is a pixel of one frame
//! (TAP-Vid's and CoTracker's `(t, x, y)`): its track covers every frame, before and after
//! the one it was chosen in.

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
    /// The human hand's body (every scene has one; only generated videos show it).
    pub hand_body: Option<usize>,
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
    /// A query point outside its frame's image.
    #[error("query point {index} at ({x}, {y}) lies outside the {w}x{h} image")]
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
    /// A query in a frame the video does not have.
    #[error("query point {index} is in frame {frame}, but the video has {frames} frames (0 to {last})", last = frames.saturating_sub(1))]
    QueryFrame {
        /// Which query.
        index: usize,
        /// Its frame.
        frame: u32,
        /// Frames of the video.
        frames: usize,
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

/// A query point: a pixel of frame `t`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(from = "QueryRepr")]
pub struct Query {
    /// The frame the point is chosen in.
    pub t: u32,
    /// Its pixel, `[column, row]`.
    pub xy: [f32; 2],
}

impl Query {
    /// A pixel of the first frame (the paper's queries).
    pub fn first(xy: [f32; 2]) -> Self {
        Query { t: 0, xy }
    }
}

/// What a stored query reads as: `{t, xy}`, or the `[x, y]` of first-frame queries that
/// pairs of format 1 hold.
#[derive(Deserialize)]
#[serde(untagged)]
enum QueryRepr {
    At { t: u32, xy: [f32; 2] },
    First([f32; 2]),
}

impl From<QueryRepr> for Query {
    fn from(r: QueryRepr) -> Self {
        match r {
            QueryRepr::At { t, xy } => Query { t, xy },
            QueryRepr::First(xy) => Query::first(xy),
        }
    }
}

/// A point tracker: a video and query points in, tracks over every frame out.
pub trait Tracker {
    /// Tracks `queries` (pixels of their own frames) through `frames`, backwards to the
    /// first frame and forwards to the last.
    fn track(&self, frames: &[Frame], queries: &[Query]) -> Result<Tracks, TrackError>;
}

/// Checks a video and its queries.
pub fn check_input(frames: &[Frame], queries: &[Query]) -> Result<(u32, u32), TrackError> {
    let Some(first) = frames.first() else { return Err(TrackError::NoFrames) };
    let (w, h) = (first.width, first.height);
    for (index, f) in frames.iter().enumerate() {
        if f.width != w || f.height != h || f.rgb.len() != (w * h * 3) as usize {
            return Err(TrackError::SizeMismatch { index, got_w: f.width, got_h: f.height, w, h });
        }
    }
    check_queries(queries, frames.len(), w, h)
}

/// Checks that every query is a pixel of a frame of a `frames`-long `w` x `h` video.
fn check_queries(queries: &[Query], frames: usize, w: u32, h: u32) -> Result<(u32, u32), TrackError> {
    for (index, q) in queries.iter().enumerate() {
        let [x, y] = q.xy;
        let inside = x >= 0.0 && y >= 0.0 && x <= (w - 1) as f32 && y <= (h - 1) as f32;
        if !inside || !x.is_finite() || !y.is_finite() {
            return Err(TrackError::QueryOutside { index, x, y, w, h });
        }
        if q.t as usize >= frames {
            return Err(TrackError::QueryFrame { index, frame: q.t, frames });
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
/// attached to the body its pixel shows in the query's frame, carried with that body's
/// pose, projected with each frame's camera, and visible when nothing renders in front of
/// it.
pub fn exact_tracks(truth: &SimTruth, queries: &[Query]) -> Result<Tracks, TrackError> {
    let t_len = truth.depth_seg.len();
    if t_len == 0 {
        return Err(TrackError::NoFrames);
    }
    if truth.body_pos.len() != t_len || truth.camera_pos.len() != t_len {
        return Err(TrackError::TruthMismatch { truth: truth.body_pos.len(), video: t_len });
    }
    let (w, h) = check_queries(queries, t_len, truth.width, truth.height)?;
    let mut anchors = Vec::with_capacity(queries.len());
    for q in queries {
        let (s, [x, y]) = (q.t as usize, q.xy);
        let seen = &truth.depth_seg[s];
        let i = (y.round() as u32 * w + x.round() as u32) as usize;
        let depth = f64::from(seen.depth_m[i]);
        let world = unproject(
            truth.camera_pos[s],
            &truth.camera_xmat[s],
            truth.fovy_deg,
            w,
            h,
            [f64::from(x), f64::from(y)],
            depth,
        );
        let body = usize::try_from(seen.geom[i]).ok().and_then(|g| truth.geom_body.get(g).copied()).unwrap_or(0);
        let (bp, bm) = (truth.body_pos[s][body], truth.body_xmat[s][body]);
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
            hand_body: env.model().name_to_id(mujoco_rs::prelude::MjtObjBase::mjOBJ_BODY, "human_hand"),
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
        self.geoms_of(self.target_body)
    }

    /// The geoms of the human hand.
    pub fn hand_geoms(&self) -> Vec<usize> {
        self.geoms_of(self.hand_body)
    }

    /// The geoms of `body` (none for no body).
    fn geoms_of(&self, body: Option<usize>) -> Vec<usize> {
        let Some(b) = body else { return Vec::new() };
        (0..self.geom_body.len()).filter(|&g| self.geom_body[g] == b).collect()
    }
}

/// The pixels (row-major indices) of one frame that show the geoms `on`.
fn pixels_of(seen: &DepthSeg, on: &[usize]) -> Vec<usize> {
    seen.geom
        .iter()
        .enumerate()
        .filter(|(_, g)| usize::try_from(**g).map(|g| on.contains(&g)).unwrap_or(false))
        .map(|(i, _)| i)
        .collect()
}

fn pixel(i: usize, width: u32) -> [f32; 2] {
    [(i as u32 % width) as f32, (i as u32 / width) as f32]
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
) -> Vec<Query> {
    let mask = pixels_of(first, on);
    let n_on = if mask.is_empty() { 0 } else { ((n as f64) * on_share).round() as usize };
    let mut out = Vec::with_capacity(n);
    for k in 0..n {
        let i = if k < n_on { mask[rng.index(mask.len())] } else { rng.index((width * height) as usize) };
        out.push(Query::first(pixel(i, width)));
    }
    out
}

/// Fewest pixels of the geoms a frame must show to hold queries on them: fewer is a sliver
/// at the image's edge or behind something, where a point's pixel says little.
pub const MIN_QUERY_PIXELS: usize = 12;

/// Samples `n` query points on the geoms `on` (the human hand, say) in the frames that
/// show them: each point's frame drawn uniformly from the frames with at least
/// [`MIN_QUERY_PIXELS`] of their pixels, its pixel uniformly from those. Empty when no
/// frame shows them.
pub fn sample_queries_over_time(truth: &SimTruth, on: &[usize], n: usize, rng: &mut SimRng) -> Vec<Query> {
    let shown: Vec<(u32, Vec<usize>)> = (0..truth.depth_seg.len())
        .map(|t| (t as u32, pixels_of(&truth.depth_seg[t], on)))
        .filter(|(_, px)| px.len() >= MIN_QUERY_PIXELS)
        .collect();
    if shown.is_empty() {
        return Vec::new();
    }
    (0..n)
        .map(|_| {
            let (t, px) = &shown[rng.index(shown.len())];
            Query { t: *t, xy: pixel(px[rng.index(px.len())], truth.width) }
        })
        .collect()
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
