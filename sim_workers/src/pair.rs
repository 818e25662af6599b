//! The paired sample of the dataset: for one robot episode, the generated human video,
//! its point tracks tau_g, the robot video's tracks tau_r, and the link to the episode's
//! MCAP (by file name and BLAKE3 hash). One MCAP file per pair, written atomically.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::episode::{McapOut, decode_image, image_message, json, ns};
use crate::error::SimError;
use crate::human::Plausibility;
use crate::preview::write_atomic;
use crate::render::Frame;
use crate::tracks::{Query, Tracks};

/// Pair format version, stored in every file. Version 2 gives each query its frame
/// (`{"t": 3, "xy": [x, y]}`); version 1, whose queries are `[x, y]` of the first frame, is
/// still read.
pub const PAIR_FORMAT_VERSION: u32 = 2;

/// The oldest pair format this build reads.
pub const PAIR_FORMAT_OLDEST: u32 = 1;

/// What was generated, and how.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GenerationInfo {
    /// Pair format version.
    pub format_version: u32,
    /// Generator identity.
    pub generator: String,
    /// Generator version.
    pub generator_version: u32,
    /// The prompt.
    pub prompt: String,
    /// Generation seed.
    pub seed: u64,
    /// Frame rate.
    pub fps: f64,
    /// The generation's cache key.
    pub cache_key: String,
    /// Plausibility label.
    pub plausibility: Plausibility,
    /// The seed of the scene the video was recorded in, when it was not generated from the
    /// robot episode's first frame (a recorded video: another placement of the same task);
    /// `None` for a generated video and in pairs written before recordings existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub recorded_scene: Option<u64>,
}

/// The robot episode a pair belongs to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeLink {
    /// File name of the episode MCAP, relative to the dataset's episode folder.
    pub file: String,
    /// BLAKE3 of its bytes, hex.
    pub blake3: String,
}

/// Tracks with the query points they started from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QueryTracks {
    /// Query points, each a pixel of its own frame.
    pub queries: Vec<Query>,
    /// The tracks.
    pub tracks: Tracks,
}

/// One paired sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Pair {
    /// The generation record.
    pub info: GenerationInfo,
    /// The robot episode.
    pub episode: EpisodeLink,
    /// The generated human video.
    pub frames: Vec<Frame>,
    /// Tracks on the generated video.
    pub tau_g: QueryTracks,
    /// Tracks on the robot video.
    pub tau_r: QueryTracks,
}

impl Pair {
    /// Writes the pair to `path` atomically.
    pub fn write(&self, path: &Path) -> Result<(), SimError> {
        let mut out = McapOut::new("gen2act-pair", path)?;
        let video = out.image_channel("/human/video")?;
        let info = out.json_channel("/human/generation", "gen2act.GenerationInfo")?;
        let link = out.json_channel("/pair/episode", "gen2act.EpisodeLink")?;
        let tau_g = out.json_channel("/tracks/tau_g", "gen2act.QueryTracks")?;
        let tau_r = out.json_channel("/tracks/tau_r", "gen2act.QueryTracks")?;
        out.put(info, 0, &json(&self.info))?;
        out.put(link, 0, &json(&self.episode))?;
        for (k, f) in self.frames.iter().enumerate() {
            let t = ns(k, self.info.fps);
            out.put(video, t, &image_message(f, t, "human"))?;
        }
        out.put(tau_g, 0, &json(&self.tau_g))?;
        out.put(tau_r, 0, &json(&self.tau_r))?;
        write_atomic(path, &out.finish()?)
    }

    /// Reads a pair written by [`Pair::write`].
    pub fn read(path: &Path) -> Result<Self, SimError> {
        let bytes = std::fs::read(path).map_err(|e| SimError::Io {
            what: "reading the pair".into(),
            path: path.to_path_buf(),
            cause: e,
        })?;
        Self::from_mcap(&bytes, path)
    }

    /// Parses pair bytes; `path` names them in errors.
    pub fn from_mcap(bytes: &[u8], path: &Path) -> Result<Self, SimError> {
        let bad = |message: String| SimError::Episode { path: PathBuf::from(path), message };
        crate::episode::check_record_lengths(bytes).map_err(bad)?;
        let (mut info, mut episode, mut tau_g, mut tau_r, mut frames) = (None, None, None, None, Vec::new());
        for msg in mcap::MessageStream::new(bytes).map_err(|e| bad(e.to_string()))? {
            let msg = msg.map_err(|e| bad(e.to_string()))?;
            let topic = msg.channel.topic.as_str();
            let pe = |e: serde_json::Error| bad(format!("message on {topic}: {e}"));
            match topic {
                "/human/generation" => info = Some(serde_json::from_slice::<GenerationInfo>(&msg.data).map_err(pe)?),
                "/pair/episode" => episode = Some(serde_json::from_slice(&msg.data).map_err(pe)?),
                "/tracks/tau_g" => tau_g = Some(serde_json::from_slice(&msg.data).map_err(pe)?),
                "/tracks/tau_r" => tau_r = Some(serde_json::from_slice(&msg.data).map_err(pe)?),
                "/human/video" => {
                    frames.push(decode_image(&msg.data).map_err(|e| bad(format!("image on {topic}: {e}")))?)
                }
                _ => {}
            }
        }
        let info = info.ok_or_else(|| bad("no /human/generation message".into()))?;
        if !(PAIR_FORMAT_OLDEST..=PAIR_FORMAT_VERSION).contains(&info.format_version) {
            return Err(bad(format!(
                "pair format version {} is not one this build reads ({PAIR_FORMAT_OLDEST} to {PAIR_FORMAT_VERSION}); regenerate it",
                info.format_version
            )));
        }
        let pair = Pair {
            info,
            episode: episode.ok_or_else(|| bad("no /pair/episode message".into()))?,
            frames,
            tau_g: tau_g.ok_or_else(|| bad("no /tracks/tau_g message".into()))?,
            tau_r: tau_r.ok_or_else(|| bad("no /tracks/tau_r message".into()))?,
        };
        if pair.tau_g.tracks.frames != pair.frames.len() {
            return Err(bad(format!(
                "tau_g covers {} frames but the video has {}",
                pair.tau_g.tracks.frames,
                pair.frames.len()
            )));
        }
        Ok(pair)
    }
}
