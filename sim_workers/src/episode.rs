//! Episodes as MCAP files that Foxglove opens.
//!
//! Channels (all JSON, with JSON schemas): `/camera/first_frame` and `/camera/front`
//! (`foxglove.CompressedImage`, PNG), `/robot/state`, `/scene/poses`, `/action` (continuous
//! and binned), `/episode/info` (the whole scene spec, operator and camera) and
//! `/episode/result`. Observation `t` and action `t` share the timestamp `t / control_hz`;
//! the frame after the last action closes the `/camera/front` stream.
//!
//! An episode is written in one go to a temporary name and renamed when complete, so a
//! file with the final name is always a whole episode.

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::{Path, PathBuf};

use base64::Engine as _;
use serde::{Deserialize, Serialize};

use crate::env::{BodyPose, EndReason, RobotState};
use crate::error::SimError;
use crate::preview::{decode_png, png_bytes, write_atomic};
use crate::render::{Frame, RenderQuality};
use crate::scene::SceneSpec;

/// Recording format version, stored in every file.
pub const FORMAT_VERSION: u32 = 1;
const LIBRARY: &str = "gen2act-sim";

/// What produced an episode and how to read its images.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeInfo {
    /// Recording format version.
    pub format_version: u32,
    /// The full scene specification (task, split, seed, objects, ...).
    pub scene: SceneSpec,
    /// `expert`, `teleop`, or a policy's name.
    pub operator: String,
    /// Policy rate, Hz.
    pub control_hz: f64,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// The shadows and multisampling its frames were rendered with (off in files written
    /// before it was recorded).
    #[serde(default)]
    pub quality: RenderQuality,
    /// Vertical field of view of the front camera, degrees.
    pub camera_fovy_deg: f64,
    /// Camera position, metres.
    pub camera_pos: [f64; 3],
    /// Camera orientation as a row-major rotation (columns: image right, image up, backwards).
    pub camera_xmat: [f64; 9],
    /// The action space the tokens index.
    pub action_space: protocol::ActionSpace,
}

/// One recorded action.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordedAction {
    /// Continuous deltas after clipping to the action space.
    pub delta: Vec<f64>,
    /// Their bins.
    pub tokens: Vec<u32>,
    /// Gripper command.
    pub gripper_closed: bool,
    /// Terminate flag; the expert's final step of a successful episode carries it.
    pub terminate: bool,
}

/// How an episode ended.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    /// Whether the success check passed.
    pub success: bool,
    /// Control steps taken.
    pub steps: u32,
    /// Why it ended.
    pub reason: EndReason,
    /// Physics steps simulated, unstowing included.
    pub physics_steps: u64,
}

/// A whole episode in memory, as recorded and as read back.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// What produced it.
    pub info: EpisodeInfo,
    /// The first frame, arm stowed out of view (I_0 of the paper).
    pub first_frame: Frame,
    /// Observation frames: one before each action, and one after the last.
    pub frames: Vec<Frame>,
    /// Robot state at each observation.
    pub states: Vec<RobotState>,
    /// Object and link poses at each observation.
    pub poses: Vec<Vec<BodyPose>>,
    /// One action per step.
    pub actions: Vec<RecordedAction>,
    /// The outcome.
    pub result: EpisodeResult,
}

#[derive(Serialize, Deserialize)]
struct Stamp {
    sec: u32,
    nsec: u32,
}

#[derive(Serialize, Deserialize)]
struct CompressedImage {
    timestamp: Stamp,
    frame_id: String,
    data: String,
    format: String,
}

/// A `foxglove.CompressedImage` JSON message holding `f` as PNG.
pub(crate) fn image_message(f: &Frame, t_ns: u64, frame_id: &str) -> Vec<u8> {
    json(&CompressedImage {
        timestamp: stamp(t_ns),
        frame_id: frame_id.into(),
        data: base64::engine::general_purpose::STANDARD.encode(png_bytes(f)),
        format: "png".into(),
    })
}

/// Decodes a `foxglove.CompressedImage` JSON message.
pub(crate) fn decode_image(data: &[u8]) -> Result<Frame, String> {
    let img: CompressedImage = serde_json::from_slice(data).map_err(|e| e.to_string())?;
    let png = base64::engine::general_purpose::STANDARD.decode(img.data).map_err(|e| e.to_string())?;
    decode_png(&png)
}

/// The JSON schema of `foxglove.CompressedImage`.
pub(crate) const IMAGE_SCHEMA: &str = r#"{"title":"foxglove.CompressedImage","type":"object","properties":{"timestamp":{"type":"object","properties":{"sec":{"type":"integer","minimum":0},"nsec":{"type":"integer","minimum":0,"maximum":999999999}}},"frame_id":{"type":"string"},"data":{"type":"string","contentEncoding":"base64"},"format":{"type":"string"}}}"#;

pub(crate) fn schema_for(title: &str) -> String {
    format!(r#"{{"title":"{title}","type":"object"}}"#)
}

pub(crate) fn ns(step: usize, hz: f64) -> u64 {
    (step as f64 / hz * 1e9).round() as u64
}

fn stamp(t_ns: u64) -> Stamp {
    Stamp { sec: (t_ns / 1_000_000_000) as u32, nsec: (t_ns % 1_000_000_000) as u32 }
}

pub(crate) fn mcap_err(path: &Path) -> impl Fn(mcap::McapError) -> SimError {
    let path = path.to_path_buf();
    move |e| SimError::Episode { path: path.clone(), message: e.to_string() }
}

pub(crate) fn json<T: Serialize>(v: &T) -> Vec<u8> {
    // Serialising these plain structs cannot fail.
    serde_json::to_vec(v).unwrap_or_default()
}

/// An MCAP file being written: JSON channels with JSON schemas, zstd chunks, sequence
/// numbers. Shared by episodes and pair files.
pub(crate) struct McapOut {
    w: mcap::Writer<Cursor<Vec<u8>>>,
    image_schema: u16,
    seq: u32,
    path: PathBuf,
}

impl McapOut {
    /// Starts a file in memory; `path` names it in errors.
    pub(crate) fn new(library: &str, path: &Path) -> Result<Self, SimError> {
        let err = mcap_err(path);
        let opts = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .profile("")
            .library(library)
            .compression_threads(0);
        let mut w = opts.create(Cursor::new(Vec::new())).map_err(&err)?;
        let image_schema =
            w.add_schema("foxglove.CompressedImage", "jsonschema", IMAGE_SCHEMA.as_bytes()).map_err(&err)?;
        Ok(McapOut { w, image_schema, seq: 0, path: path.to_path_buf() })
    }

    /// A channel of `foxglove.CompressedImage` messages.
    pub(crate) fn image_channel(&mut self, topic: &str) -> Result<u16, SimError> {
        self.w.add_channel(self.image_schema, topic, "json", &BTreeMap::new()).map_err(mcap_err(&self.path))
    }

    /// A channel of JSON messages whose schema is titled `title`.
    pub(crate) fn json_channel(&mut self, topic: &str, title: &str) -> Result<u16, SimError> {
        let err = mcap_err(&self.path);
        let s = self.w.add_schema(title, "jsonschema", schema_for(title).as_bytes()).map_err(&err)?;
        self.w.add_channel(s, topic, "json", &BTreeMap::new()).map_err(&err)
    }

    /// Writes one message at `t_ns`.
    pub(crate) fn put(&mut self, channel_id: u16, t_ns: u64, data: &[u8]) -> Result<(), SimError> {
        self.seq += 1;
        let header =
            mcap::records::MessageHeader { channel_id, sequence: self.seq, log_time: t_ns, publish_time: t_ns };
        self.w.write_to_known_channel(&header, data).map_err(mcap_err(&self.path))
    }

    /// Writes a metadata record.
    pub(crate) fn metadata(&mut self, name: &str, metadata: BTreeMap<String, String>) -> Result<(), SimError> {
        self.w.write_metadata(&mcap::records::Metadata { name: name.into(), metadata }).map_err(mcap_err(&self.path))
    }

    /// Finishes the file and returns its bytes.
    pub(crate) fn finish(mut self) -> Result<Vec<u8>, SimError> {
        self.w.finish().map_err(mcap_err(&self.path))?;
        Ok(self.w.into_inner().into_inner())
    }
}

impl Episode {
    /// The MCAP bytes of this episode.
    pub fn to_mcap(&self, path_for_errors: &Path) -> Result<Vec<u8>, SimError> {
        let mut out = McapOut::new(LIBRARY, path_for_errors)?;
        let first = out.image_channel("/camera/first_frame")?;
        let front = out.image_channel("/camera/front")?;
        let info = out.json_channel("/episode/info", "gen2act.EpisodeInfo")?;
        let state = out.json_channel("/robot/state", "gen2act.RobotState")?;
        let poses = out.json_channel("/scene/poses", "gen2act.BodyPoses")?;
        let action = out.json_channel("/action", "gen2act.Action")?;
        let result = out.json_channel("/episode/result", "gen2act.EpisodeResult")?;
        let hz = self.info.control_hz;
        out.put(info, 0, &json(&self.info))?;
        out.put(first, 0, &image_message(&self.first_frame, 0, "front"))?;
        for (t, f) in self.frames.iter().enumerate() {
            let at = ns(t, hz);
            out.put(front, at, &image_message(f, at, "front"))?;
            if let Some(s) = self.states.get(t) {
                out.put(state, at, &json(s))?;
            }
            if let Some(p) = self.poses.get(t) {
                out.put(poses, at, &json(p))?;
            }
            if let Some(a) = self.actions.get(t) {
                out.put(action, at, &json(a))?;
            }
        }
        out.put(result, ns(self.frames.len().saturating_sub(1), hz), &json(&self.result))?;
        let scene = &self.info.scene;
        let meta: BTreeMap<String, String> = [
            ("task", scene.task.clone()),
            ("split", scene.split.to_string()),
            ("seed", scene.seed.to_string()),
            ("instruction", scene.instruction.clone()),
            ("operator", self.info.operator.clone()),
            ("success", self.result.success.to_string()),
            ("steps", self.result.steps.to_string()),
            ("format_version", FORMAT_VERSION.to_string()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect();
        out.metadata("gen2act.episode", meta)?;
        out.finish()
    }

    /// Writes the episode to `path` atomically.
    pub fn write(&self, path: &Path) -> Result<(), SimError> {
        let bytes = self.to_mcap(path)?;
        write_atomic(path, &bytes)
    }

    /// Reads an episode written by [`Episode::write`].
    pub fn read(path: &Path) -> Result<Self, SimError> {
        let bytes = std::fs::read(path).map_err(|e| SimError::Io {
            what: "reading the episode".into(),
            path: path.to_path_buf(),
            cause: e,
        })?;
        Self::from_mcap(&bytes, path)
    }

    /// Parses episode bytes; `path` names them in errors.
    pub fn from_mcap(bytes: &[u8], path: &Path) -> Result<Self, SimError> {
        let bad = |message: String| SimError::Episode { path: PathBuf::from(path), message };
        check_record_lengths(bytes).map_err(bad)?;
        let mut info: Option<EpisodeInfo> = None;
        let mut first: Option<Frame> = None;
        let mut result: Option<EpisodeResult> = None;
        let (mut frames, mut states, mut poses, mut actions) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let stream = mcap::MessageStream::new(bytes).map_err(|e| bad(e.to_string()))?;
        for msg in stream {
            let msg = msg.map_err(|e| bad(e.to_string()))?;
            let topic = msg.channel.topic.as_str();
            let parse_err = |e: serde_json::Error| bad(format!("message on {topic}: {e}"));
            let image = |data: &[u8]| decode_image(data).map_err(|e| bad(format!("image on {topic}: {e}")));
            match topic {
                "/episode/info" => info = Some(serde_json::from_slice(&msg.data).map_err(parse_err)?),
                "/camera/first_frame" => first = Some(image(&msg.data)?),
                "/camera/front" => frames.push(image(&msg.data)?),
                "/robot/state" => states.push(serde_json::from_slice(&msg.data).map_err(parse_err)?),
                "/scene/poses" => poses.push(serde_json::from_slice(&msg.data).map_err(parse_err)?),
                "/action" => actions.push(serde_json::from_slice(&msg.data).map_err(parse_err)?),
                "/episode/result" => result = Some(serde_json::from_slice(&msg.data).map_err(parse_err)?),
                _ => {}
            }
        }
        let info = info.ok_or_else(|| bad("no /episode/info message".into()))?;
        if info.format_version != FORMAT_VERSION {
            return Err(bad(format!(
                "recording format version {} is not {FORMAT_VERSION}; re-record it with this version of g2a",
                info.format_version
            )));
        }
        let result = result.ok_or_else(|| bad("no /episode/result message (was the recording cut short?)".into()))?;
        let first_frame = first.ok_or_else(|| bad("no /camera/first_frame image".into()))?;
        if frames.len() != actions.len() + 1 || states.len() != frames.len() {
            return Err(bad(format!(
                "{} frames, {} states and {} actions do not line up",
                frames.len(),
                states.len(),
                actions.len()
            )));
        }
        Ok(Episode { info, first_frame, frames, states, poses, actions, result })
    }

    /// The continuous actions as a `steps x dims` array.
    pub fn action_array(&self) -> Vec<Vec<f64>> {
        self.actions.iter().map(|a| a.delta.clone()).collect()
    }

    /// The binned actions as a `steps x dims` array.
    pub fn token_array(&self) -> Vec<Vec<u32>> {
        self.actions.iter().map(|a| a.tokens.clone()).collect()
    }

    /// The measured grip-centre positions as a `frames x 3` array.
    pub fn ee_array(&self) -> Vec<[f64; 3]> {
        self.states.iter().map(|s| s.ee_pos).collect()
    }
}

/// The longest record an MCAP file of `len` bytes may hold, decompressed: 64 times the file
/// (JSON compresses, images hardly) and at least 1 MiB, at most 1 GiB.
fn record_length_limit(len: usize) -> usize {
    len.saturating_mul(64).clamp(1 << 20, 1 << 30)
}

/// Refuses MCAP bytes in which a record, or a chunk's content, claims a length past
/// [`record_length_limit`]. The mcap crate's message stream trusts those lengths (a forged
/// one made it allocate exabytes, found by the `episode` and `pair` fuzz targets), so every
/// reader of a worker-written file walks it once with a bounded reader first.
pub(crate) fn check_record_lengths(bytes: &[u8]) -> Result<(), String> {
    use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
    let limit = record_length_limit(bytes.len());
    let mut reader = LinearReader::new_with_options(LinearReaderOptions::default().with_record_length_limit(limit));
    let mut at = 0usize;
    while let Some(event) = reader.next_event() {
        match event.map_err(|e| e.to_string())? {
            LinearReadEvent::ReadRequest(want) => {
                let take = want.min(bytes.len() - at);
                reader.insert(take).copy_from_slice(&bytes[at..at + take]);
                reader.notify_read(take);
                at += take;
            }
            LinearReadEvent::Record { .. } => {}
        }
    }
    Ok(())
}
