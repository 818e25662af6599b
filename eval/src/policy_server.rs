//! Policy placement on a server: a worker with the `policy` capability serves every policy
//! checkpoint of the cluster at `g2a/<cluster>/policy/<worker id>`, and rollouts on sim
//! workers anywhere ask it for their actions (`placement = "server:<worker id>"` on an
//! `eval` or `chain` stage), so one accelerator host can serve many CPU sim hosts.
//!
//! The contract is [`protocol::msg::PolicyCall`]: `Begin` conditions a checkpoint on an
//! episode's generated video (the server fetches the checkpoint from the cluster's artifacts
//! into its cache and keeps it loaded), `Act` returns the next action chunk from the last
//! robot frames, `End` forgets the episode. The server computes every `Act` that is waiting
//! when it is free in one batched call per checkpoint (continuous batching: the busier it
//! is, the larger its batches), up to `max_batch`. The same seed gives the same actions as
//! in-process placement: the server runs the same checkpoint on the same bytes (tested).

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;

use blobstore::BlobStore;
use protocol::msg::{self, PolicyAnswer, PolicyCall, PolicyRequest, keys};
use protocol::{Action, ArtifactId};
use telemetry::prometheus::{Histogram, HistogramOpts};
use trainer::{EnvCondition, Image, Policy};
use worker::ExecError;
use zenoh::Wait;

use crate::rollout::Actor;

/// How a policy server batches and what it keeps.
#[derive(Debug, Clone, Copy)]
pub struct ServeSettings {
    /// The most `Act` calls computed in one batch.
    pub max_batch: usize,
    /// Episodes kept at once; beyond it the least recently used is forgotten (a caller that
    /// died never sends `End`).
    pub max_episodes: usize,
    /// Checkpoints kept loaded at once; beyond it the least recently used is dropped (and
    /// loaded again from the cache if an episode still asks for it).
    pub max_policies: usize,
}

impl Default for ServeSettings {
    fn default() -> Self {
        ServeSettings { max_batch: 32, max_episodes: 4096, max_policies: 8 }
    }
}

/// A running policy server.
pub struct PolicyServer {
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl PolicyServer {
    /// Serves under the worker's id on its session, fetching checkpoints into its cache.
    pub fn start(sc: &worker::ServiceContext, settings: ServeSettings) -> Result<Self, String> {
        let (session, cluster, name) = (sc.session.clone(), sc.cluster, sc.worker);
        let (cache, token, registry) = (sc.cache.clone(), sc.token.clone(), &sc.metrics.registry);
        let queryable = session
            .declare_queryable(keys::policy_server(cluster, name))
            .wait()
            .map_err(|e| format!("declaring the policy server `{name}`: {e}"))?;
        let batch_sizes = telemetry::register(
            registry,
            Histogram::with_opts(
                HistogramOpts::new("g2a_policy_server_batch_size", "Episodes computed in one batched policy call")
                    .buckets(vec![1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0]),
            ),
        );
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let cluster = cluster.to_string();
        let thread = std::thread::Builder::new()
            .name("g2a-policy-server".into())
            .spawn(move || {
                let mut state = Served {
                    session,
                    cluster,
                    cache,
                    token,
                    settings,
                    policies: HashMap::new(),
                    episodes: HashMap::new(),
                    clock: 0,
                };
                while !flag.load(Ordering::Relaxed) {
                    let first = match queryable.recv_timeout(Duration::from_millis(200)) {
                        Ok(Some(q)) => q,
                        Ok(None) => continue,
                        Err(_) => break,
                    };
                    let mut waiting = vec![first];
                    while waiting.len() < settings.max_batch.max(1) {
                        match queryable.try_recv() {
                            Ok(Some(q)) => waiting.push(q),
                            _ => break,
                        }
                    }
                    state.serve(waiting, &batch_sizes);
                }
            })
            .map_err(|e| e.to_string())?;
        Ok(PolicyServer { stop, thread: Some(thread) })
    }

    /// The policy server as a worker service: it serves every checkpoint of the cluster
    /// under the worker's id.
    pub fn service(settings: ServeSettings) -> worker::StartService {
        Box::new(move |sc: &worker::ServiceContext| {
            let server = PolicyServer::start(sc, settings)?;
            Ok(Box::new(server) as Box<dyn worker::Service>)
        })
    }

    /// Stops serving (after the batch in hand).
    pub fn close(mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl worker::Service for PolicyServer {
    fn close(self: Box<Self>) {
        PolicyServer::close(*self)
    }
}

/// An `Act` call waiting for its batch: the query, the episode, the robot frames.
type WaitingAct = (zenoh::query::Query, String, Vec<Image>);

struct Episode {
    checkpoint: ArtifactId,
    cond: EnvCondition,
    used: u64,
}

struct Served {
    session: zenoh::Session,
    cluster: String,
    cache: BlobStore,
    token: protocol::Token,
    settings: ServeSettings,
    /// Loaded checkpoints, with when each was last used.
    policies: HashMap<ArtifactId, (Policy, u64)>,
    episodes: HashMap<String, Episode>,
    clock: u64,
}

fn reply(query: &zenoh::query::Query, answer: &PolicyAnswer) {
    let _ = query.reply(query.key_expr().clone(), msg::encode(answer)).wait();
}

/// `frames` RGB images of `size` x `size` from `bytes`.
fn images(bytes: &[u8], frames: u32, size: u32) -> Result<Vec<Image>, String> {
    let (n, s) = (frames as usize, size as usize);
    let one = s * s * 3;
    if n == 0 || s == 0 || bytes.len() != n * one {
        return Err(format!("{} bytes are not {n} RGB frames of {s}x{s}", bytes.len()));
    }
    Ok(bytes.chunks_exact(one).map(|c| Image { width: s, height: s, rgb: c.to_vec() }).collect())
}

/// Drops the least recently `used` entries of `map` until one more fits under `max` (at
/// least 1).
fn make_room<K: Clone + Eq + std::hash::Hash, V>(map: &mut HashMap<K, V>, max: usize, used: impl Fn(&V) -> u64) {
    while map.len() >= max.max(1) {
        let Some(oldest) = map.iter().min_by_key(|(_, v)| used(v)).map(|(k, _)| k.clone()) else { return };
        map.remove(&oldest);
    }
}

impl Served {
    /// The loaded policy of checkpoint `id`, loaded now (fetched first if the cache lacks it)
    /// if it is not, making room by dropping the least recently used.
    fn policy(&mut self, id: &ArtifactId) -> Result<&Policy, String> {
        self.clock += 1;
        if !self.policies.contains_key(id) {
            let got = worker::transfer::download(&self.session, &self.cluster, id, &self.cache, &self.token)
                .map_err(|e| format!("fetching checkpoint {id}: {e}"))?;
            let p = Policy::load(&got.path).map_err(|e| format!("checkpoint {id}: {e}"))?;
            make_room(&mut self.policies, self.settings.max_policies, |(_, used)| *used);
            self.policies.insert(id.clone(), (p, self.clock));
        }
        let clock = self.clock;
        let (policy, used) = self.policies.get_mut(id).ok_or_else(|| "the policy vanished".to_string())?;
        *used = clock;
        Ok(policy)
    }

    fn serve(&mut self, waiting: Vec<zenoh::query::Query>, batch_sizes: &Histogram) {
        // The `Act` calls, computed together below.
        let mut acts: Vec<WaitingAct> = Vec::new();
        for query in waiting {
            let payload = query.payload().map(|z| z.to_bytes().into_owned()).unwrap_or_default();
            let (call, bytes) = match msg::decode_with_bytes::<PolicyRequest>(&payload) {
                Ok((PolicyRequest { token, call }, bytes)) if token.matches(&self.token) => (call, bytes),
                Ok((PolicyRequest { call, .. }, _)) => {
                    let episode = call.episode().to_string();
                    let reason = "the call does not carry the cluster's token".to_string();
                    reply(&query, &PolicyAnswer::Refused { episode, reason });
                    continue;
                }
                Err(e) => {
                    let reason = format!("malformed policy call: {e}");
                    reply(&query, &PolicyAnswer::Refused { episode: String::new(), reason });
                    continue;
                }
            };
            match call {
                PolicyCall::Begin { episode, checkpoint, instruction, frames, size } => {
                    let answer = match self.begin(&episode, &checkpoint, &instruction, bytes, frames, size) {
                        Ok(variant) => PolicyAnswer::Ready { episode, variant },
                        Err(reason) => PolicyAnswer::Refused { episode, reason },
                    };
                    reply(&query, &answer);
                }
                PolicyCall::Act { episode, frames, size } => match images(bytes, frames, size) {
                    Ok(history) => acts.push((query, episode, history)),
                    Err(reason) => reply(&query, &PolicyAnswer::Refused { episode, reason }),
                },
                PolicyCall::End { episode } => {
                    self.episodes.remove(&episode);
                    reply(&query, &PolicyAnswer::Ended { episode });
                }
            }
        }
        // One batched call per checkpoint.
        let mut by_checkpoint: Vec<(ArtifactId, Vec<WaitingAct>)> = Vec::new();
        for act in acts {
            // Looked up now, after the batch's `End` and `Begin` calls (which forget episodes).
            let Some(id) = self.episodes.get(&act.1).map(|e| e.checkpoint.clone()) else {
                let (query, episode, _) = act;
                let reason = format!("episode `{episode}` is unknown here (never begun, or forgotten); begin it again");
                reply(&query, &PolicyAnswer::Refused { episode, reason });
                continue;
            };
            match by_checkpoint.iter_mut().find(|(c, _)| *c == id) {
                Some((_, group)) => group.push(act),
                None => by_checkpoint.push((id, vec![act])),
            }
        }
        for (id, group) in by_checkpoint {
            self.clock += 1;
            for (_, episode, _) in &group {
                if let Some(e) = self.episodes.get_mut(episode) {
                    e.used = self.clock;
                }
            }
            // Loaded again if it was dropped to make room while its episodes ran.
            let result = self.policy(&id).map(|_| ()).and_then(|()| {
                let (policy, _) = self.policies.get(&id).ok_or_else(|| format!("checkpoint {id} is not loaded"))?;
                let envs: Vec<(&[Image], &EnvCondition)> =
                    group.iter().map(|(_, e, h)| (h.as_slice(), &self.episodes[e].cond)).collect();
                policy.act(&envs).map_err(|e| e.to_string())
            });
            batch_sizes.observe(group.len() as f64);
            let batch = u32::try_from(group.len()).unwrap_or(u32::MAX);
            match result {
                Ok(chunks) => {
                    for ((query, episode, _), actions) in group.into_iter().zip(chunks) {
                        reply(&query, &PolicyAnswer::Actions { episode, actions, batch });
                    }
                }
                Err(reason) => {
                    for (query, episode, _) in group {
                        reply(&query, &PolicyAnswer::Refused { episode, reason: reason.clone() });
                    }
                }
            }
        }
    }

    fn begin(
        &mut self,
        episode: &str,
        checkpoint: &ArtifactId,
        instruction: &str,
        bytes: &[u8],
        frames: u32,
        size: u32,
    ) -> Result<String, String> {
        let video = images(bytes, frames, size)?;
        let policy = self.policy(checkpoint)?;
        let want = policy.meta().config.model.image;
        if size as usize != want {
            return Err(format!("the video is {size}x{size}; checkpoint {checkpoint} takes {want}x{want} frames"));
        }
        let variant = policy.meta().variant_name.clone();
        let cond = policy.condition(&video, instruction).map_err(|e| e.to_string())?;
        self.clock += 1;
        make_room(&mut self.episodes, self.settings.max_episodes, |e| e.used);
        self.episodes.insert(episode.to_string(), Episode { checkpoint: checkpoint.clone(), cond, used: self.clock });
        Ok(variant)
    }
}

/// The sim worker's side: where a stage's policies are served.
pub struct PolicyClient {
    session: zenoh::Session,
    key: String,
    name: String,
    timeout: Duration,
    token: protocol::Token,
}

static EPISODES: AtomicU64 = AtomicU64::new(0);

impl PolicyClient {
    /// The policy server `name` of `cluster`, waiting at most `timeout` per call; the calls
    /// carry `token`.
    pub fn new(session: zenoh::Session, cluster: &str, name: &str, timeout: Duration, token: protocol::Token) -> Self {
        PolicyClient { session, key: keys::policy_server(cluster, name), name: name.to_string(), timeout, token }
    }

    fn call(&self, call: &PolicyCall, images: &[Image]) -> Result<PolicyAnswer, ExecError> {
        self.call_within(call, images, self.timeout)
    }

    fn call_within(&self, call: &PolicyCall, images: &[Image], timeout: Duration) -> Result<PolicyAnswer, ExecError> {
        let mut bytes = Vec::with_capacity(images.iter().map(|i| i.rgb.len()).sum());
        for i in images {
            bytes.extend_from_slice(&i.rgb);
        }
        let request = PolicyRequest { token: self.token.clone(), call: call.clone() };
        let answer = worker::call_within(&self.session, &self.key, msg::encode_with_bytes(&request, &bytes), timeout)
            .ok_or_else(|| {
                ExecError::Transport(format!(
                    "policy server `{}` did not answer within {:.0} s at {}; start a worker with the `policy` capability and id `{}`, or use placement = \"in-process\"",
                    self.name,
                    timeout.as_secs_f64(),
                    self.key,
                    self.name
                ))
            })?;
        msg::decode::<PolicyAnswer>(&answer)
            .map_err(|e| ExecError::Transport(format!("policy server `{}`: malformed answer: {e}", self.name)))
    }

    /// Begins an episode of `checkpoint` conditioned on `video` (frames at the policy's size)
    /// and `instruction`.
    pub fn begin(
        &self,
        checkpoint: &ArtifactId,
        video: &[Image],
        instruction: &str,
    ) -> Result<RemoteActor<'_>, ExecError> {
        let episode = format!(
            "{}-{}-{}",
            std::process::id(),
            EPISODES.fetch_add(1, Ordering::Relaxed),
            std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0)
        );
        let size = video.first().map(|i| i.width).unwrap_or(0);
        let call = PolicyCall::Begin {
            episode: episode.clone(),
            checkpoint: checkpoint.clone(),
            instruction: instruction.to_string(),
            frames: u32::try_from(video.len()).map_err(|_| ExecError::BadInput("too many video frames".into()))?,
            size: u32::try_from(size).map_err(|_| ExecError::BadInput("frames too large".into()))?,
        };
        match self.call(&call, video)? {
            PolicyAnswer::Ready { episode: e, .. } if e == episode => Ok(RemoteActor { client: self, episode }),
            // The answer does not say which kind of refusal it is: the attempt is retried.
            PolicyAnswer::Refused { reason, .. } => {
                Err(ExecError::Failed(format!("policy server `{}` refused the episode: {reason}", self.name)))
            }
            other => Err(ExecError::Transport(format!("policy server `{}` answered {other:?} to a begin", self.name))),
        }
    }
}

/// One episode's actions from a policy server.
pub struct RemoteActor<'a> {
    client: &'a PolicyClient,
    episode: String,
}

impl Actor for RemoteActor<'_> {
    fn act(&mut self, history: &[Image]) -> Result<Vec<Action>, ExecError> {
        let size = history.first().map(|i| i.width).unwrap_or(0);
        let call = PolicyCall::Act {
            episode: self.episode.clone(),
            frames: u32::try_from(history.len()).map_err(|_| ExecError::BadInput("too many frames".into()))?,
            size: u32::try_from(size).map_err(|_| ExecError::BadInput("frames too large".into()))?,
        };
        match self.client.call(&call, history)? {
            PolicyAnswer::Actions { episode, actions, .. } if episode == self.episode => Ok(actions),
            PolicyAnswer::Refused { reason, .. } => {
                Err(ExecError::Failed(format!("policy server `{}`: {reason}", self.client.name)))
            }
            other => {
                Err(ExecError::Transport(format!("policy server `{}` answered {other:?} to an act", self.client.name)))
            }
        }
    }
}

impl Drop for RemoteActor<'_> {
    fn drop(&mut self) {
        // Best effort, and quick (a rollout that failed because the server is gone must not
        // wait the whole timeout again): a server that misses it forgets the episode when it
        // needs the room.
        let end = PolicyCall::End { episode: self.episode.clone() };
        let _ = self.client.call_within(&end, &[], END_TIMEOUT.min(self.client.timeout));
    }
}

/// When the server stops answering mid-episode, the rollout fails with its error; this is
/// the timeout a stage gets unless it sets `policy_timeout_secs`.
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(30);

/// How long an episode's `End` waits for its answer.
const END_TIMEOUT: Duration = Duration::from_secs(2);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_must_match_their_header() {
        assert_eq!(images(&[0u8; 2 * 4 * 4 * 3], 2, 4).expect("two frames").len(), 2);
        assert!(images(&[0u8; 10], 1, 4).expect_err("short").contains("not 1 RGB frames of 4x4"));
        assert!(images(&[], 0, 4).is_err());
    }
}
