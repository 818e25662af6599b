//! External video generators over Zenoh: the client (a [`VideoGenerator`] that any
//! `generate` task can use) and the serving side (a loop that answers requests with a
//! generation function), following the contract of [`protocol::msg::GenerateRequest`].
//!
//! The client checks everything a model server could get wrong: no answer within the
//! timeout, a refusal, a frame count other than the one asked for, missing or repeated
//! frames, frames that do not decode or have another size. Each is an error that names
//! the generator; nothing half-received is returned.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use protocol::msg::{self, GenerateReply, GenerateRequest, keys};
use sim_workers::preview::{decode_png, png_bytes};
use sim_workers::{Frame, GeneratedVideo, GenerationRequest, Plausibility, SimError, VideoGenerator};
use zenoh::Wait;

/// A video generator served elsewhere on the cluster.
pub struct ZenohGenerator {
    session: zenoh::Session,
    key: String,
    id: String,
    timeout: Duration,
    requests: u64,
}

impl ZenohGenerator {
    /// The generator `name` of `cluster`, waiting at most `timeout` for a whole video.
    pub fn new(session: zenoh::Session, cluster: &str, name: &str, timeout: Duration) -> Self {
        ZenohGenerator {
            session,
            key: keys::generator(cluster, name),
            id: format!("zenoh/{name}"),
            timeout,
            requests: 0,
        }
    }

    fn err(&self, message: String) -> SimError {
        SimError::Generator { generator: self.id.clone(), message }
    }
}

impl VideoGenerator for ZenohGenerator {
    fn id(&self) -> &str {
        &self.id
    }

    fn version(&self) -> u32 {
        1
    }

    fn generate(&mut self, request: &GenerationRequest) -> Result<GeneratedVideo, SimError> {
        self.requests += 1;
        let first = &request.first_frame;
        let id = format!("{}-{}-{}", std::process::id(), self.requests, request.seed);
        let req = GenerateRequest {
            request: id.clone(),
            prompt: request.prompt.clone(),
            seed: request.seed,
            frames: request.frames,
            width: first.width,
            height: first.height,
            fps: request.fps,
        };
        let started = Instant::now();
        let replies = self
            .session
            .get(&self.key)
            .payload(msg::encode_with_bytes(&req, &png_bytes(first)))
            .consolidation(zenoh::query::ConsolidationMode::None)
            .timeout(self.timeout)
            .wait()
            .map_err(|e| self.err(format!("query failed: {e}")))?;
        let mut got = Received { id: &id, key: &self.key, req: &req, accepted: None, frames: BTreeMap::new() };
        while let Ok(reply) = replies.recv() {
            let Ok(sample) = reply.result() else { continue };
            let payload = sample.payload().to_bytes();
            got.take(&payload).map_err(|message| self.err(message))?;
            if got.accepted.is_some() && got.frames.len() == req.frames as usize {
                break;
            }
        }
        let Received { accepted, frames, .. } = got;
        let Some((generator, _)) = accepted else {
            return Err(self.err(format!(
                "no answer within {:.1} s at {}; is the generator server running?",
                started.elapsed().as_secs_f64(),
                self.key
            )));
        };
        if frames.len() != req.frames as usize {
            return Err(self.err(format!(
                "timed out after {:.1} s with {} of {} frames",
                started.elapsed().as_secs_f64(),
                frames.len(),
                req.frames
            )));
        }
        Ok(GeneratedVideo {
            generator,
            generator_version: self.version(),
            prompt: request.prompt.clone(),
            seed: request.seed,
            fps: request.fps,
            frames: frames.into_values().collect(),
            // A video model cannot know whether its video is plausible.
            plausibility: Plausibility::Plausible,
        })
    }
}

/// What has arrived of one request's video so far.
struct Received<'a> {
    id: &'a str,
    key: &'a str,
    req: &'a GenerateRequest,
    /// The generator that accepted, and the frames it will send.
    accepted: Option<(String, u32)>,
    frames: BTreeMap<u32, Frame>,
}

impl Received<'_> {
    /// Takes one reply; an error is a broken contract, in words for [`ZenohGenerator::err`].
    fn take(&mut self, payload: &[u8]) -> Result<(), String> {
        let (id, req) = (self.id, self.req);
        let (line, bytes) =
            msg::decode_with_bytes::<GenerateReply>(payload).map_err(|e| format!("malformed reply: {e}"))?;
        match line {
            GenerateReply::Refused { request, reason } if request == id => {
                return Err(format!("refused the request: {reason}"));
            }
            GenerateReply::Accepted { request, generator, frames: n } if request == id => {
                if n != req.frames {
                    return Err(format!("will send {n} frames, {} were asked for", req.frames));
                }
                // Two servers under one name would interleave their frames.
                if self.accepted.is_some() {
                    return Err(format!(
                        "more than one server answered at {}; give each generator server its own name",
                        self.key
                    ));
                }
                self.accepted = Some((generator, n));
            }
            GenerateReply::Frame { request, index } if request == id => {
                if index >= req.frames {
                    return Err(format!("sent frame {index}, only {} were asked for", req.frames));
                }
                let frame = decode_png(bytes).map_err(|e| format!("frame {index} does not decode: {e}"))?;
                if (frame.width, frame.height) != (req.width, req.height) {
                    return Err(format!(
                        "frame {index} is {}x{}, {}x{} was asked for",
                        frame.width, frame.height, req.width, req.height
                    ));
                }
                if self.frames.insert(index, frame).is_some() {
                    return Err(format!("sent frame {index} twice"));
                }
            }
            // Another request's reply (a retried query): not ours.
            _ => {}
        }
        Ok(())
    }
}

/// What a generation function gets: the request and its decoded first frame.
pub type GenerateFn = dyn Fn(&GenerateRequest, &Frame) -> Result<Vec<Frame>, String> + Send + Sync;

/// Serves generator `name` on `cluster` with `generate` until the session closes: the
/// serving side of the contract, for reference servers and tests. `generator` is the id
/// and version it announces.
pub fn serve(
    session: &zenoh::Session,
    cluster: &str,
    name: &str,
    generator: &str,
    generate: &GenerateFn,
) -> Result<(), String> {
    let q = session.declare_queryable(keys::generator(cluster, name)).wait().map_err(|e| e.to_string())?;
    while let Ok(query) = q.recv() {
        let payload = query.payload().map(|z| z.to_bytes().into_owned()).unwrap_or_default();
        let reply = |line: &GenerateReply, bytes: &[u8]| {
            let _ = query.reply(query.key_expr().clone(), msg::encode_with_bytes(line, bytes)).wait();
        };
        let (req, png) = match msg::decode_with_bytes::<GenerateRequest>(&payload) {
            Ok(x) => x,
            Err(e) => {
                reply(
                    &GenerateReply::Refused { request: String::new(), reason: format!("malformed request: {e}") },
                    &[],
                );
                continue;
            }
        };
        let refuse = |reason: String| reply(&GenerateReply::Refused { request: req.request.clone(), reason }, &[]);
        let first = match decode_png(png) {
            Ok(f) => f,
            Err(e) => {
                refuse(format!("the first frame does not decode: {e}"));
                continue;
            }
        };
        match generate(&req, &first) {
            Ok(frames) => {
                let n = u32::try_from(frames.len()).unwrap_or(u32::MAX);
                reply(
                    &GenerateReply::Accepted {
                        request: req.request.clone(),
                        generator: generator.to_string(),
                        frames: n,
                    },
                    &[],
                );
                for (index, f) in frames.iter().enumerate() {
                    let index = u32::try_from(index).unwrap_or(u32::MAX);
                    reply(&GenerateReply::Frame { request: req.request.clone(), index }, &png_bytes(f));
                }
            }
            Err(e) => refuse(e),
        }
    }
    Ok(())
}

/// A stand-in "model": the first frame drifting sideways and brightening over time,
/// deterministic in the seed. It honours the contract and nothing more; it is what the
/// reference server and the contract's tests serve.
pub fn drifting_first_frame(req: &GenerateRequest, first: &Frame) -> Result<Vec<Frame>, String> {
    if req.frames == 0 || req.frames > 1000 {
        return Err(format!("asked for {} frames; serve 1 to 1000", req.frames));
    }
    if (first.width, first.height) != (req.width, req.height) {
        return Err(format!(
            "the first frame is {}x{}, the request says {}x{}",
            first.width, first.height, req.width, req.height
        ));
    }
    let (w, h) = (first.width as usize, first.height as usize);
    let dir: i64 = if req.seed.is_multiple_of(2) { 1 } else { -1 };
    Ok((0..req.frames)
        .map(|t| {
            let shift = dir * i64::from(t) / 2;
            let mut rgb = vec![0u8; w * h * 3];
            for y in 0..h {
                for x in 0..w {
                    let sx = (x as i64 - shift).clamp(0, w as i64 - 1) as usize;
                    for c in 0..3 {
                        let v = first.rgb[(y * w + sx) * 3 + c];
                        rgb[(y * w + x) * 3 + c] = v.saturating_add((t / 4) as u8);
                    }
                }
            }
            Frame { width: first.width, height: first.height, rgb }
        })
        .collect())
}
