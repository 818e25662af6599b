//! Where a stage's policies run: in the sim worker's process, or on a policy server.

use std::time::{Duration, Instant};

use protocol::records::PolicyInfo;
use protocol::stage::PlacementParams;
use trainer::{Decode, Image, Policy};
use worker::{ExecError, TaskContext};

use crate::policy_server::{DEFAULT_TIMEOUT, PolicyClient};
use crate::rollout::{Actor, LocalActor, RolloutTiming};

/// Where a stage's policies run: in the sim worker's process (the default), or on a
/// policy server (`placement = "server:NAME"`, NAME a worker with the `policy` capability).
pub enum Placement {
    /// In this process.
    InProcess,
    /// On a policy server.
    Server(PolicyClient),
}

impl Placement {
    /// From the stage's `placement` and `policy_timeout_secs` parameters.
    pub fn from_params(ctx: &TaskContext, p: &PlacementParams) -> Self {
        let protocol::stage::Placement::Server(name) = &p.placement else {
            return Placement::InProcess;
        };
        let timeout = match p.policy_timeout_secs {
            0 => DEFAULT_TIMEOUT,
            s => Duration::from_secs(s),
        };
        Placement::Server(PolicyClient::new(ctx.session.clone(), ctx.cluster, name, timeout, ctx.token.clone()))
    }

    /// An actor for one episode of `policy` (checkpoint `info.checkpoint`) conditioned on
    /// `video` and `instruction`, its actions read as `decode` says (a policy server reads
    /// the most likely bins only); the conditioning counts as inference time.
    pub fn actor<'a>(
        &'a self,
        info: &PolicyInfo,
        policy: &'a Policy,
        (video, instruction): (&[Image], &str),
        decode: Decode,
        timing: &mut RolloutTiming,
    ) -> Result<Box<dyn Actor + 'a>, ExecError> {
        let t = Instant::now();
        let actor: Box<dyn Actor + 'a> = match self {
            Placement::InProcess => Box::new(LocalActor::new(policy, video, instruction)?.decoding(decode)),
            Placement::Server(_) if decode != Decode::Mode => {
                return Err(ExecError::BadInput(format!(
                    "`decode = \"mean\"` runs in process only; {}",
                    protocol::stage::DECODE_ON_A_SERVER
                )));
            }
            Placement::Server(client) => {
                let id = protocol::ArtifactId::try_from(info.checkpoint.clone()).map_err(ExecError::BadInput)?;
                Box::new(client.begin(&id, video, instruction)?)
            }
        };
        timing.inference_s += t.elapsed().as_secs_f64();
        Ok(actor)
    }
}
