//! Data-parallel training on libtorch's own c10d (SPEC §10): one process per rank, the
//! rendezvous and collectives of `torchrun` and DDP (TCPStore, ProcessGroupGloo), bound through
//! the small C++ shim `c10d_shim.cpp` that build.rs compiles against the same libtorch.
//!
//! - [`RankEnv`]: which rank this process is (torchrun's environment).
//! - [`ProcessGroup`]: the collectives, with errors that name a lost rank.
//! - [`DataParallel`]: what training does with them: the start-up broadcast of rank 0's
//!   variables, the all-gather of embeddings for global negatives, the bucketed gradient
//!   all-reduce, and the per-epoch check that every rank holds the same parameters.
//! - [`launch`]: `--nproc-per-node N`, N ranks on this machine under one supervisor.
//!
//! The gradient all-reduce overlaps backward as DDP's does: the shim hooks every parameter and
//! starts a bucket's all-reduce as soon as backward has produced its last gradient
//! ([`GradientReducer`]).

mod env;
mod group;
pub mod launch;

use std::time::Duration;

use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::error::TrainError;
use crate::model::{info_nce, Mcrl, HEAD_PREFIXES};
use crate::optim::{Adam, Divergence};

pub use env::RankEnv;
pub use group::{nccl_built, GradientReducer, ProcessGroup};

/// Which embeddings the contrastive loss contrasts with when several ranks train.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Negatives {
    /// Every rank's embeddings (all-gathered; gradients reach the local ones), so that W ranks
    /// of B train the model one process of W·B would (CLIP's gather-with-gradient).
    Global,
    /// Each rank's own batch, as the authors ran DDP.
    Local,
}

impl Negatives {
    pub fn name(self) -> &'static str {
        match self {
            Self::Global => "global",
            Self::Local => "local",
        }
    }
}

impl std::str::FromStr for Negatives {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "global" => Ok(Self::Global),
            "local" => Ok(Self::Local),
            o => Err(format!(
                "unknown negatives `{o}` (expected global or local)"
            )),
        }
    }
}

/// The c10d backend of the collectives.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Backend {
    /// ProcessGroupGloo: CPU tensors, and CUDA ones through host copies.
    Gloo,
    /// ProcessGroupNCCL: CUDA tensors, GPU to GPU (a CUDA build given NCCL's headers).
    Nccl,
}

impl Backend {
    pub fn name(self) -> &'static str {
        match self {
            Self::Gloo => "gloo",
            Self::Nccl => "nccl",
        }
    }

    /// `requested`, or NCCL for CUDA devices when this build has it (Gloo otherwise), as
    /// torchrun's scripts pick; NCCL asked of a build without it, or for the CPU, is refused.
    pub fn choose(requested: Option<Backend>, device: Device) -> Result<Backend, TrainError> {
        match requested {
            None if device.is_cuda() && nccl_built() => Ok(Self::Nccl),
            None => Ok(Self::Gloo),
            Some(Self::Nccl) if !nccl_built() => Err(TrainError::Config(
                "--dist-backend nccl: this mcrl-train was built without NCCL (build it with TCH_FORCE_CUDA=1 and the headers of scripts/nccl-headers.sh; docs/distributed.md), or use --dist-backend gloo".into(),
            )),
            Some(Self::Nccl) if !device.is_cuda() => Err(TrainError::Config(
                "--dist-backend nccl needs CUDA devices (--device cuda); use gloo on the CPU".into(),
            )),
            Some(b) => Ok(b),
        }
    }
}

impl std::str::FromStr for Backend {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "gloo" => Ok(Self::Gloo),
            "nccl" => Ok(Self::Nccl),
            o => Err(format!("unknown backend `{o}` (expected gloo or nccl)")),
        }
    }
}

/// DDP's default bucket size.
const BUCKET_BYTES: i64 = 25 << 20;

/// The variable whose gradient every rank computes whole under global negatives: the
/// temperature enters every logit, and every rank computes every logit.
const REPLICATED_GRADIENT: &str = "logit_scale";

/// The variables of `vs` that `select` keeps, in name order: the one order every rank agrees on
/// for a collective over them.
fn variables_by_name(vs: &VarStore, select: impl Fn(&Tensor) -> bool) -> Vec<(String, Tensor)> {
    let mut vars: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .filter(|(_, t)| select(t))
        .collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars
}

/// One rank's share of data-parallel training.
pub struct DataParallel {
    /// Built at the first step, from the optimiser's parameters; released before `group`.
    reducer: Option<GradientReducer>,
    group: ProcessGroup,
    negatives: Negatives,
    sync_bn: bool,
    bucket_bytes: i64,
}

impl Drop for DataParallel {
    fn drop(&mut self) {
        if let Some(r) = self.reducer.take() {
            r.release(&self.group);
        }
    }
}

impl DataParallel {
    /// Joins `env`'s group over Gloo.
    pub fn join(
        env: &RankEnv,
        timeout: Duration,
        negatives: Negatives,
    ) -> Result<Self, TrainError> {
        Self::join_over(env, timeout, negatives, Backend::Gloo)
    }

    pub fn join_over(
        env: &RankEnv,
        timeout: Duration,
        negatives: Negatives,
        backend: Backend,
    ) -> Result<Self, TrainError> {
        Ok(Self {
            reducer: None,
            group: ProcessGroup::join(env, timeout, backend)?,
            negatives,
            sync_bn: false,
            bucket_bytes: BUCKET_BYTES,
        })
    }

    /// Synchronised BatchNorm: the encoders' outputs are gathered (with gradients to the local
    /// ones) and every rank runs the projectors and fusion over the whole global batch, so
    /// their BatchNorms see the statistics of every rank's samples, forward and backward, and
    /// the running statistics agree on every rank. The loss is the same as without it (the
    /// global one, or the mean of the ranks' own, per `negatives`).
    pub fn with_sync_bn(mut self, on: bool) -> Self {
        self.sync_bn = on;
        self
    }

    /// Gradient buckets of at most `bytes` (DDP's default, 25 MiB, otherwise).
    pub fn with_bucket_bytes(mut self, bytes: i64) -> Self {
        self.bucket_bytes = bytes.max(1);
        self
    }

    /// The gradient buckets, and how many of the last step's all-reduces started while
    /// backward was still running; (0, 0) before the first step.
    pub fn bucket_counts(&self) -> (usize, usize) {
        self.reducer
            .as_ref()
            .map_or((0, 0), GradientReducer::counts)
    }

    pub fn rank(&self) -> usize {
        self.group.rank()
    }

    pub fn world(&self) -> usize {
        self.group.world()
    }

    pub fn negatives(&self) -> Negatives {
        self.negatives
    }

    /// Every variable of `vs` (weights and buffers) becomes rank 0's, as DDP does at its start.
    pub fn broadcast_variables(&mut self, vs: &VarStore) -> Result<(), TrainError> {
        self.broadcast_where(vs, |_| true)
    }

    /// The buffers (BatchNorm's running statistics) become rank 0's, as DDP's
    /// `broadcast_buffers` does before every forward. Nothing to do for a model without any,
    /// nor with synchronised BatchNorm (every rank computes the same statistics).
    pub fn broadcast_buffers(&mut self, vs: &VarStore) -> Result<(), TrainError> {
        if self.sync_bn {
            return Ok(());
        }
        self.broadcast_where(vs, |t| !t.requires_grad())
    }

    fn broadcast_where(
        &mut self,
        vs: &VarStore,
        select: impl Fn(&Tensor) -> bool,
    ) -> Result<(), TrainError> {
        let _g = tch::no_grad_guard();
        for (_, mut t) in variables_by_name(vs, select) {
            let mut c = t.contiguous();
            self.group.broadcast(&mut c, 0)?;
            t.copy_(&c);
        }
        Ok(())
    }

    /// Every rank's `local` (B, d) concatenated in rank order, with this rank's rows the live
    /// `local` (its gradient flows back) and the others' detached copies.
    pub fn gather_with_grad(&mut self, local: &Tensor) -> Result<Tensor, TrainError> {
        let gathered = self.group.all_gather(&local.detach())?;
        let rank = self.rank();
        let parts: Vec<Tensor> = gathered
            .into_iter()
            .enumerate()
            .map(|(r, t)| if r == rank { local.shallow_clone() } else { t })
            .collect();
        Ok(Tensor::cat(&parts, 0))
    }

    /// The contrastive loss of this rank's batch (images u8, states, actions, on the model's
    /// device): over every rank's embeddings with global negatives, over this rank's own
    /// otherwise; with synchronised BatchNorm, see [`DataParallel::with_sync_bn`].
    pub fn batch_loss(
        &mut self,
        model: &Mcrl,
        images: &Tensor,
        state: &Tensor,
        action: &Tensor,
    ) -> Result<Tensor, TrainError> {
        if !self.sync_bn {
            let e = model.forward(images, state, action, true);
            return match self.negatives {
                Negatives::Global => {
                    let locomotion = self.gather_with_grad(&e.locomotion)?;
                    let scene = self.gather_with_grad(&e.scene)?;
                    Ok(info_nce(&locomotion, &scene, &model.logit_scale))
                }
                Negatives::Local => Ok(model.loss(&e)),
            };
        }
        let local = model.features(images, state, action, true);
        let batch = local.state.size()[0];
        let all = local.try_map(|t| self.gather_with_grad(t))?;
        let e = model.heads(&all, true);
        match self.negatives {
            Negatives::Global => Ok(model.loss(&e)),
            Negatives::Local => {
                // Every rank's own loss, averaged: what DDP's mean of the ranks' gradients
                // optimises, computed whole on each rank here.
                let per_rank: Vec<Tensor> = (0..self.world() as i64)
                    .map(|r| {
                        let rows = |t: &Tensor| t.narrow(0, r * batch, batch);
                        info_nce(&rows(&e.locomotion), &rows(&e.scene), &model.logit_scale)
                    })
                    .collect();
                Ok(Tensor::stack(&per_rank, 0).mean(Kind::Float))
            }
        }
    }

    /// Whether every rank computed `name`'s whole gradient (the ranks' copies are averaged)
    /// rather than the part that flows through its own samples (they are summed).
    fn replicated(&self, name: &str) -> bool {
        match (self.sync_bn, self.negatives) {
            (true, _) => HEAD_PREFIXES.iter().any(|p| name.starts_with(p)),
            (false, Negatives::Global) => name == REPLICATED_GRADIENT,
            (false, Negatives::Local) => true,
        }
    }

    /// One optimiser step on `loss`: every rank backpropagates (even a non-finite loss: the
    /// all-reduce needs everyone), the gradients and the loss are reduced, and the NaN guard
    /// judges the reduced values, so that all ranks refuse, or take, the same step. Returns
    /// the loss averaged over ranks and the gradient norm (before clipping).
    pub fn step(
        &mut self,
        opt: &mut Adam,
        loss: &Tensor,
        clip: Option<f64>,
    ) -> Result<Result<(f64, f64), Divergence>, TrainError> {
        if self.reducer.is_none() {
            let params: Vec<Tensor> = opt
                .params()
                .iter()
                .map(|(_, p)| p.shallow_clone())
                .collect();
            let scale: Vec<f64> = opt
                .params()
                .iter()
                .map(|(name, _)| self.gradient_scale(name))
                .collect();
            let reducer =
                GradientReducer::new(&mut self.group, &params, &scale, self.bucket_bytes)?;
            self.reducer = Some(reducer);
        }
        let local = loss.double_value(&[]);
        opt.zero_grad();
        if let Some(r) = self.reducer.as_mut() {
            r.prepare();
        }
        loss.backward();
        if let Some(r) = self.reducer.as_mut() {
            r.finish(&mut self.group)?;
        }
        let mut total = Tensor::from_slice(&[local]);
        self.group.all_reduce_sum(&mut total)?;
        let lv = total.double_value(&[0]) / self.world() as f64;
        if !lv.is_finite() {
            return Ok(Err(Divergence {
                what: "loss",
                value: lv,
            }));
        }
        let gn = opt.clip_grad_norm(clip);
        if !gn.is_finite() {
            return Ok(Err(Divergence {
                what: "gradient norm",
                value: gn,
            }));
        }
        opt.step();
        Ok(Ok((lv, gn)))
    }

    /// What the sum over ranks of `name`'s gradient is multiplied by. Local negatives average
    /// the ranks' gradients (DDP); global negatives sum them, since each rank's backward gave
    /// the part of the global loss's gradient that flows through its own embeddings, except
    /// for the temperature's, which each rank computed whole (with synchronised BatchNorm:
    /// everything after the encoders), and which is averaged.
    fn gradient_scale(&self, name: &str) -> f64 {
        if self.replicated(name) {
            1.0 / self.world() as f64
        } else {
            1.0
        }
    }

    /// Stops the run when any rank's trainable parameters differ from rank 0's: a checksum
    /// (Σp and Σp² of every parameter, in double) is all-gathered and compared exactly.
    pub fn check_parameters(&mut self, vs: &VarStore, epoch: usize) -> Result<(), TrainError> {
        let _g = tch::no_grad_guard();
        let vars = variables_by_name(vs, Tensor::requires_grad);
        let mut sums = Vec::with_capacity(2 * vars.len());
        for (_, t) in &vars {
            let d = t.to_kind(Kind::Double);
            sums.push(d.sum(Kind::Double).to_device(Device::Cpu).reshape([1]));
            sums.push(
                d.square()
                    .sum(Kind::Double)
                    .to_device(Device::Cpu)
                    .reshape([1]),
            );
        }
        let mine = Tensor::cat(&sums, 0);
        let all = self.group.all_gather(&mine)?;
        let reference: Vec<f64> = Vec::try_from(&all[0]).unwrap_or_default();
        for (r, theirs) in all.iter().enumerate().skip(1) {
            let theirs: Vec<f64> = Vec::try_from(theirs).unwrap_or_default();
            if let Some(i) = (0..reference.len())
                .find(|&i| theirs.get(i).map(|v| v.to_bits()) != Some(reference[i].to_bits()))
            {
                return Err(TrainError::Distributed {
                    rank: self.rank(),
                    world: self.world(),
                    reason: format!(
                        "after epoch {epoch}, rank {r}'s parameters differ from rank 0's (first `{}`): the ranks no longer train one model",
                        vars[i / 2].0
                    ),
                });
            }
        }
        Ok(())
    }

    pub fn barrier(&mut self) -> Result<(), TrainError> {
        self.group.barrier()
    }
}
