//! The learned predictors (tch): TartanDrive's GRU world model and Informer, both predicting
//! per-step pose differences that are accumulated (paper §5.1), both optionally fed the frozen
//! MCRL4OR locomotion embedding of the history.
//!
//! Shared input handling ("instance-normalised inputs", paper §5.1): the 27 history features
//! are first standardised with train-split statistics, then normalised per sample and feature
//! over time, `(z − mean_t) / max(std_t, 1)` (the SPEC §6 instance normalisation). Because that
//! removes each sample's level (its speed, say), the per-sample means and the last frame's
//! standardised features (54 numbers, the *context*) are passed on beside the normalised
//! sequence, as reversible instance normalisation does.
//!
//! **GRU** (TartanDrive's world model): a latent of the history — from scratch, the last
//! hidden state of a GRU over the normalised sequence; with `--encoder M`, the frozen 128-d
//! locomotion embedding instead — is concatenated with the context and mapped by a 2-layer MLP
//! (tanh) to the initial hidden state of a rollout GRU, which reads the future actions (each
//! through a linear layer + ReLU) and emits, per step, the 7 pose differences (scaled by the
//! train statistics of the differences) that are summed into the trajectory.
//!
//! **Informer** ([`crate::informer`]: Informer2020's, ProbSparse self-attention, distilling,
//! generative decoder, in the MCRL4OR authors' configuration): the encoder reads the normalised
//! history (`enc_in` = 27), the decoder `label_len` history actions (the start token) followed
//! by the `pred_len` future actions, normalised like the history's action channels (`dec_in` =
//! 2; the authors' `exp.py` feeds actions there too, `label_len=0`); a horizon shorter than
//! `pred_len` is padded with zeros, Informer's placeholder. With `--encoder M` the frozen
//! embedding is added to the embedded encoder tokens through the authors' learned per-token
//! scales (`pretrain_sensor_map`; it must be `d_model` wide). Ours, not Informer2020's: the
//! context, through a linear layer (`context`), is added to every embedded token of both.
//! The ProbSparse key samples come from a seeded stream (training seeds it with `--seed`;
//! the predictor restarts it from 0 for every call, so a prediction does not depend on
//! earlier ones).

use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use crate::error::DynError;
use crate::features::{Normaliser, N_FEAT};
use crate::geometry::POSE_LEN;
use crate::informer::{Informer, InformerConfig, KeySampler};

/// Action channels: the last two of the 27 history features.
const ACTION: std::ops::Range<i64> = (N_FEAT as i64 - 2)..(N_FEAT as i64);

/// Which network, and its sizes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum NetConfig {
    Gru {
        hidden: i64,
        action_embed: i64,
    },
    /// Informer2020's constructor arguments; `seq_len` and `pred_len` are the window's
    /// history and horizon frames.
    Informer(InformerConfig),
}

impl NetConfig {
    pub fn gru() -> Self {
        NetConfig::Gru {
            hidden: 64,
            action_embed: 16,
        }
    }

    /// The MCRL4OR authors' Informer ([`InformerConfig::authors`]) for a window of `history`
    /// and `horizon` frames.
    pub fn informer(history: usize, horizon: usize) -> Self {
        NetConfig::Informer(InformerConfig::authors(history as i64, horizon as i64))
    }
}

/// A batch on the network's device.
pub struct NetInput {
    /// (B, h, 27) raw history features.
    pub hist: Tensor,
    /// (B, f, 2) future actions.
    pub fut: Tensor,
    /// (B, 128) frozen locomotion embedding, when the model uses one.
    pub emb: Option<Tensor>,
}

struct Norm {
    feat_mean: Tensor,
    feat_std: Tensor,
    delta_mean: Tensor,
    delta_std: Tensor,
}

impl Norm {
    fn new(n: &Normaliser, device: Device) -> Self {
        let t = |v: &[f32]| Tensor::from_slice(v).to_device(device);
        Self {
            feat_mean: t(&n.feat_mean),
            feat_std: t(&n.feat_std),
            delta_mean: t(&n.delta_mean),
            delta_std: t(&n.delta_std),
        }
    }

    /// Instance-normalised sequence (B, h, 27), context (B, 54), and the per-sample mean and
    /// std (B, 1, 27) it used.
    fn inputs(&self, hist: &Tensor) -> Normalised {
        let z = (hist - &self.feat_mean) / &self.feat_std;
        let mean = z.mean_dim(1, true, Kind::Float);
        let std = if z.size()[1] > 1 {
            z.std_correction(1, 1, true).clamp_min(1.0)
        } else {
            z.ones_like().narrow(1, 0, 1)
        };
        let seq = (&z - &mean) / &std;
        let last = z.select(1, -1);
        let ctx = Tensor::cat(&[mean.squeeze_dim(1), last], 1);
        Normalised {
            seq,
            ctx,
            mean,
            std,
        }
    }

    /// Future actions (B, f, 2) normalised as the history's action channels were.
    fn actions(&self, fut: &Tensor, n: &Normalised) -> Tensor {
        let pick = |t: &Tensor| t.narrow(-1, ACTION.start, ACTION.end - ACTION.start);
        let z = (fut - pick(&self.feat_mean)) / pick(&self.feat_std);
        (z - pick(&n.mean)) / pick(&n.std)
    }

    /// Per-step normalised differences (B, f, 7) → accumulated relative poses (B, f, 7),
    /// starting from the identity pose.
    fn accumulate(&self, out: &Tensor) -> Tensor {
        let deltas = out * &self.delta_std + &self.delta_mean;
        let mut start = vec![0f32; POSE_LEN];
        start[POSE_LEN - 1] = 1.0;
        let start = Tensor::from_slice(&start).to_device(out.device());
        deltas.cumsum(1, Kind::Float) + start
    }
}

struct Normalised {
    seq: Tensor,
    ctx: Tensor,
    mean: Tensor,
    std: Tensor,
}

const CTX: i64 = 2 * N_FEAT as i64;

struct InformerBody {
    net: Informer,
    context: nn::Linear,
}

struct GruBody {
    hist_gru: Option<nn::GRU>,
    h0_1: nn::Linear,
    h0_2: nn::Linear,
    act: nn::Linear,
    roll: nn::GRU,
    out: nn::Linear,
}

enum Body {
    Gru(Box<GruBody>),
    Informer(Box<InformerBody>),
}

pub struct DynamicsNet {
    norm: Norm,
    body: Body,
    uses_embedding: bool,
}

fn linear(p: nn::Path, i: i64, o: i64) -> nn::Linear {
    nn::linear(p, i, o, Default::default())
}

impl DynamicsNet {
    /// `emb_dim`: the width of the frozen embedding (None: trained from scratch).
    pub fn new(
        p: &nn::Path,
        cfg: &NetConfig,
        norm: &Normaliser,
        emb_dim: Option<i64>,
    ) -> Result<Self, DynError> {
        let rnn = nn::RNNConfig {
            batch_first: true,
            ..Default::default()
        };
        let body = match *cfg {
            NetConfig::Gru {
                hidden,
                action_embed,
            } => {
                let (hist_gru, latent) = match emb_dim {
                    Some(d) => (None, d),
                    None => (
                        Some(nn::gru(p / "history_gru", N_FEAT as i64, hidden, rnn)),
                        hidden,
                    ),
                };
                Body::Gru(Box::new(GruBody {
                    hist_gru,
                    h0_1: linear(p / "h0" / "0", CTX + latent, hidden),
                    h0_2: linear(p / "h0" / "2", hidden, hidden),
                    act: linear(p / "action", 2, action_embed),
                    roll: nn::gru(p / "rollout_gru", action_embed, hidden, rnn),
                    out: linear(p / "head", hidden, POSE_LEN as i64),
                }))
            }
            NetConfig::Informer(ref c) => {
                let bad = |m: String| Err(DynError::Config(m));
                if (c.enc_in, c.dec_in, c.c_out) != (N_FEAT as i64, 2, POSE_LEN as i64) {
                    return bad(format!(
                        "this Informer maps {} history and {} decoder channels to {}; the dynamics predictor needs {N_FEAT}, 2 and {POSE_LEN}",
                        c.enc_in, c.dec_in, c.c_out
                    ));
                }
                if c.label_len > c.seq_len {
                    return bad(format!(
                        "the Informer's start token of {} steps is longer than its {} history steps",
                        c.label_len, c.seq_len
                    ));
                }
                if let Some(e) = emb_dim.filter(|e| *e != c.d_model) {
                    return bad(format!(
                        "the frozen embedding is {e} wide and the Informer's d_model is {}: the authors add it to the tokens unprojected, so they must agree",
                        c.d_model
                    ));
                }
                Body::Informer(Box::new(InformerBody {
                    net: Informer::new(&(p / "informer"), c, KeySampler::seeded(0))?,
                    context: linear(p / "context", CTX, c.d_model),
                }))
            }
        };
        Ok(Self {
            norm: Norm::new(norm, p.device()),
            body,
            uses_embedding: emb_dim.is_some(),
        })
    }

    /// Restarts the stream of ProbSparse key samples (a no-op for the GRU).
    pub fn reseed(&self, seed: u64) {
        if let Body::Informer(b) = &self.body {
            b.net.sampler().reseed(seed);
        }
    }

    pub fn uses_embedding(&self) -> bool {
        self.uses_embedding
    }

    /// Accumulated relative poses (B, f, 7); the quaternion part is not yet normalised.
    /// `train`: training mode (BatchNorm batch statistics, dropout).
    pub fn forward_t(&self, x: &NetInput, train: bool) -> Result<Tensor, DynError> {
        if self.uses_embedding != x.emb.is_some() {
            return Err(DynError::Input(format!(
                "this network {} a locomotion embedding, and the batch {} one",
                if self.uses_embedding {
                    "needs"
                } else {
                    "takes no"
                },
                if x.emb.is_some() { "has" } else { "has no" }
            )));
        }
        let n = self.norm.inputs(&x.hist);
        let (seq, ctx) = (&n.seq, &n.ctx);
        let out = match &self.body {
            Body::Gru(g) => {
                let GruBody {
                    hist_gru,
                    h0_1,
                    h0_2,
                    act,
                    roll,
                    out,
                } = &**g;
                let latent = match (hist_gru, &x.emb) {
                    (Some(g), _) => {
                        let (_, state) = nn::RNN::seq(g, seq);
                        state.0.select(0, -1)
                    }
                    (None, Some(e)) => e.shallow_clone(),
                    // Checked above: a GRU without a history GRU was built for an embedding.
                    (None, None) => return Err(DynError::Input("no embedding".into())),
                };
                let h0 = h0_1
                    .forward(&Tensor::cat(&[ctx.shallow_clone(), latent], 1))
                    .relu()
                    .apply(h0_2)
                    .tanh();
                let a = act.forward(&x.fut).relu();
                let (y, _) = nn::RNN::seq_init(roll, &a, &nn::GRUState(h0.unsqueeze(0)));
                out.forward(&y)
            }
            Body::Informer(b) => {
                let c = b.net.config();
                let f = x.fut.size()[1];
                if f > c.pred_len {
                    return Err(DynError::Input(format!(
                        "this Informer predicts {} steps, the batch asks for {f}",
                        c.pred_len
                    )));
                }
                let mut dec = vec![seq
                    .narrow(1, seq.size()[1] - c.label_len, c.label_len)
                    .narrow(2, ACTION.start, ACTION.end - ACTION.start)];
                dec.push(self.norm.actions(&x.fut, &n));
                if f < c.pred_len {
                    let s = x.fut.size();
                    dec.push(Tensor::zeros(
                        [s[0], c.pred_len - f, s[2]],
                        (Kind::Float, x.fut.device()),
                    ));
                }
                let tokens = b.context.forward(ctx);
                b.net
                    .forward_t(
                        seq,
                        &Tensor::cat(&dec, 1),
                        x.emb.as_ref(),
                        Some(&tokens),
                        train,
                    )?
                    .narrow(1, 0, f)
            }
        };
        Ok(self.norm.accumulate(&out))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::informer::AttnKind;

    fn norm() -> Normaliser {
        Normaliser {
            feat_mean: vec![0.0; N_FEAT],
            feat_std: vec![1.0; N_FEAT],
            delta_mean: vec![0.0; POSE_LEN],
            delta_std: vec![1.0; POSE_LEN],
            target_std: vec![1.0; POSE_LEN],
        }
    }

    fn small_informer(prob: bool) -> NetConfig {
        NetConfig::Informer(InformerConfig {
            d_model: 16,
            n_heads: 3,
            e_layers: 2,
            d_layers: 1,
            d_ff: 32,
            attn: if prob { AttnKind::Prob } else { AttnKind::Full },
            mix: prob,
            max_len: 64,
            ..InformerConfig::authors(10, 6)
        })
    }

    #[test]
    fn informer_takes_shorter_horizons_and_checks_widths() {
        let vs = nn::VarStore::new(Device::Cpu);
        let net = DynamicsNet::new(&vs.root(), &small_informer(true), &norm(), None).unwrap();
        let x = NetInput {
            hist: Tensor::randn([2, 10, N_FEAT as i64], (Kind::Float, Device::Cpu)),
            fut: Tensor::randn([2, 4, 2], (Kind::Float, Device::Cpu)),
            emb: None,
        };
        assert_eq!(net.forward_t(&x, true).unwrap().size(), vec![2, 4, 7]);
        // The same seed gives the same ProbSparse samples, hence the same prediction.
        net.reseed(0);
        let a = net.forward_t(&x, false).unwrap();
        net.reseed(0);
        let b = net.forward_t(&x, false).unwrap();
        assert_eq!((a - b).abs().max().double_value(&[]), 0.0);
        let err = DynamicsNet::new(
            &(vs.root() / "x"),
            &small_informer(true),
            &norm(),
            Some(128),
        )
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default();
        assert!(err.contains("128 wide"), "{err}");
    }

    #[test]
    fn shapes_and_causality() {
        tch::manual_seed(1);
        for (cfg, emb) in [
            (NetConfig::gru(), None),
            (NetConfig::gru(), Some(128)),
            (small_informer(false), None),
            (small_informer(false), Some(16)),
        ] {
            let vs = nn::VarStore::new(Device::Cpu);
            let net = DynamicsNet::new(&vs.root(), &cfg, &norm(), emb).unwrap();
            let x = NetInput {
                hist: Tensor::randn([3, 10, N_FEAT as i64], (Kind::Float, Device::Cpu)),
                fut: Tensor::randn([3, 6, 2], (Kind::Float, Device::Cpu)),
                emb: emb.map(|d| Tensor::randn([3, d], (Kind::Float, Device::Cpu))),
            };
            let y = net.forward_t(&x, false).unwrap();
            assert_eq!(y.size(), vec![3, 6, 7]);
            // A later action never changes an earlier step of the rollout GRU. (Informer's
            // decoder tokens come from a circular conv over time: the last action reaches the
            // first token, as in Informer2020.)
            if matches!(cfg, NetConfig::Informer(_)) {
                continue;
            }
            let fut2 = x.fut.copy();
            let _ = fut2.narrow(1, 5, 1).fill_(9.0);
            let y2 = net
                .forward_t(
                    &NetInput {
                        hist: x.hist.shallow_clone(),
                        fut: fut2,
                        emb: x.emb.as_ref().map(|e| e.shallow_clone()),
                    },
                    false,
                )
                .unwrap();
            let early = (y.narrow(1, 0, 5) - y2.narrow(1, 0, 5))
                .abs()
                .max()
                .double_value(&[]);
            assert!(early < 1e-5, "{cfg:?}: {early}");
        }
    }
}
