//! The learned predictors (tch): TartanDrive's GRU world model and an Informer-style
//! encoder-decoder, both predicting per-step pose differences that are accumulated (paper
//! §5.1), both optionally fed the frozen MCRL4OR locomotion embedding of the history.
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
//! **Informer-style**: a transformer encoder over the history tokens and a decoder over the
//! future-action tokens that emits all steps at once (Informer's generative decoder), with
//! causal self-attention in the decoder and cross-attention to the encoder. Every token of
//! both gets the projected context and, with `--encoder M`, the projected state embedding
//! added (paper appendix, Fig. "Diagram of locomotion state encoder"), plus a sinusoidal
//! position. Left out from Informer2020: ProbSparse self-attention (full attention is cheap at
//! 80 tokens) and the distilling convolutions between encoder layers.

use serde::{Deserialize, Serialize};
use tch::nn::{self, Module};
use tch::{Device, Kind, Tensor};

use crate::error::DynError;
use crate::features::{Normaliser, N_FEAT};
use crate::geometry::POSE_LEN;

/// Which network, and its sizes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum NetConfig {
    Gru {
        hidden: i64,
        action_embed: i64,
    },
    Informer {
        d_model: i64,
        heads: i64,
        encoder_layers: i64,
        decoder_layers: i64,
        ff: i64,
    },
}

impl NetConfig {
    pub fn gru() -> Self {
        NetConfig::Gru {
            hidden: 64,
            action_embed: 16,
        }
    }

    pub fn informer() -> Self {
        NetConfig::Informer {
            d_model: 32,
            heads: 4,
            encoder_layers: 2,
            decoder_layers: 1,
            ff: 64,
        }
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

    /// (instance-normalised sequence (B, h, 27), context (B, 54)).
    fn inputs(&self, hist: &Tensor) -> (Tensor, Tensor) {
        let z = (hist - &self.feat_mean) / &self.feat_std;
        let mean = z.mean_dim(1, true, Kind::Float);
        let std = if z.size()[1] > 1 {
            z.std_correction(1, 1, true).clamp_min(1.0)
        } else {
            z.ones_like().narrow(1, 0, 1)
        };
        let seq = (&z - &mean) / std;
        let last = z.select(1, -1);
        let ctx = Tensor::cat(&[mean.squeeze_dim(1), last], 1);
        (seq, ctx)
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

const CTX: i64 = 2 * N_FEAT as i64;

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
    Informer(Box<Informer>),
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
    pub fn new(p: &nn::Path, cfg: &NetConfig, norm: &Normaliser, emb_dim: Option<i64>) -> Self {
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
            NetConfig::Informer {
                d_model,
                heads,
                encoder_layers,
                decoder_layers,
                ff,
            } => Body::Informer(Box::new(Informer::new(
                &(p / "informer"),
                d_model,
                heads,
                encoder_layers,
                decoder_layers,
                ff,
                emb_dim,
            ))),
        };
        Self {
            norm: Norm::new(norm, p.device()),
            body,
            uses_embedding: emb_dim.is_some(),
        }
    }

    pub fn uses_embedding(&self) -> bool {
        self.uses_embedding
    }

    /// Accumulated relative poses (B, f, 7); the quaternion part is not yet normalised.
    pub fn forward(&self, x: &NetInput) -> Result<Tensor, DynError> {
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
        let (seq, ctx) = self.norm.inputs(&x.hist);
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
                        let (_, state) = nn::RNN::seq(g, &seq);
                        state.0.select(0, -1)
                    }
                    (None, Some(e)) => e.shallow_clone(),
                    // Checked above: a GRU without a history GRU was built for an embedding.
                    (None, None) => return Err(DynError::Input("no embedding".into())),
                };
                let h0 = h0_1
                    .forward(&Tensor::cat(&[ctx, latent], 1))
                    .relu()
                    .apply(h0_2)
                    .tanh();
                let a = act.forward(&x.fut).relu();
                let (y, _) = nn::RNN::seq_init(roll, &a, &nn::GRUState(h0.unsqueeze(0)));
                out.forward(&y)
            }
            Body::Informer(inf) => inf.forward(&seq, &ctx, &x.fut, x.emb.as_ref()),
        };
        Ok(self.norm.accumulate(&out))
    }
}

/// Multi-head attention, written out (q, k, v and output projections).
struct Attention {
    q: nn::Linear,
    k: nn::Linear,
    v: nn::Linear,
    o: nn::Linear,
    heads: i64,
}

impl Attention {
    fn new(p: nn::Path, d: i64, heads: i64) -> Self {
        Self {
            q: linear(&p / "q", d, d),
            k: linear(&p / "k", d, d),
            v: linear(&p / "v", d, d),
            o: linear(&p / "o", d, d),
            heads,
        }
    }

    fn forward(&self, x: &Tensor, mem: &Tensor, causal: bool) -> Tensor {
        let (b, t, d) = x.size3().unwrap_or((0, 0, 0));
        let s = mem.size()[1];
        let dh = d / self.heads;
        let split = |y: Tensor, len: i64| y.view([b, len, self.heads, dh]).transpose(1, 2);
        let q = split(self.q.forward(x), t);
        let k = split(self.k.forward(mem), s);
        let v = split(self.v.forward(mem), s);
        let mut scores = q.matmul(&k.transpose(-2, -1)) / (dh as f64).sqrt();
        if causal {
            let mask = Tensor::ones([t, s], (Kind::Bool, x.device())).triu(1);
            scores = scores.masked_fill(&mask, f64::NEG_INFINITY);
        }
        let att = scores.softmax(-1, Kind::Float).matmul(&v);
        self.o
            .forward(&att.transpose(1, 2).contiguous().view([b, t, d]))
    }
}

struct Block {
    self_att: Attention,
    cross: Option<Attention>,
    ff1: nn::Linear,
    ff2: nn::Linear,
    norms: Vec<nn::LayerNorm>,
}

impl Block {
    fn new(p: nn::Path, d: i64, heads: i64, ff: i64, cross: bool) -> Self {
        let n = if cross { 3 } else { 2 };
        Self {
            self_att: Attention::new(&p / "self", d, heads),
            cross: cross.then(|| Attention::new(&p / "cross", d, heads)),
            ff1: linear(&p / "ff1", d, ff),
            ff2: linear(&p / "ff2", ff, d),
            norms: (0..n)
                .map(|i| nn::layer_norm(&p / format!("norm{i}"), vec![d], Default::default()))
                .collect(),
        }
    }

    /// Post-norm residual blocks, as in the original transformer and Informer.
    fn forward(&self, x: &Tensor, mem: Option<&Tensor>, causal: bool) -> Tensor {
        let mut x = (x + self.self_att.forward(x, x, causal)).apply(&self.norms[0]);
        let mut i = 1;
        if let (Some(c), Some(m)) = (&self.cross, mem) {
            x = (&x + c.forward(&x, m, false)).apply(&self.norms[i]);
            i += 1;
        }
        let y = self.ff2.forward(&self.ff1.forward(&x).gelu("none"));
        (x + y).apply(&self.norms[i])
    }
}

struct Informer {
    d: i64,
    enc_in: nn::Linear,
    dec_in: nn::Linear,
    ctx: nn::Linear,
    emb: Option<nn::Linear>,
    enc: Vec<Block>,
    dec: Vec<Block>,
    out: nn::Linear,
}

impl Informer {
    fn new(
        p: &nn::Path,
        d: i64,
        heads: i64,
        enc_layers: i64,
        dec_layers: i64,
        ff: i64,
        emb_dim: Option<i64>,
    ) -> Self {
        Self {
            d,
            enc_in: linear(p / "enc_in", N_FEAT as i64, d),
            dec_in: linear(p / "dec_in", 2, d),
            ctx: linear(p / "ctx", CTX, d),
            emb: emb_dim.map(|e| linear(p / "state_embedding", e, d)),
            enc: (0..enc_layers)
                .map(|i| Block::new(p / format!("enc{i}"), d, heads, ff, false))
                .collect(),
            dec: (0..dec_layers)
                .map(|i| Block::new(p / format!("dec{i}"), d, heads, ff, true))
                .collect(),
            out: linear(p / "head", d, POSE_LEN as i64),
        }
    }

    /// Sinusoidal positions `start .. start + len`, (len, d).
    fn positions(&self, start: i64, len: i64, device: Device) -> Tensor {
        let pos = Tensor::arange_start(start, start + len, (Kind::Float, device)).unsqueeze(1);
        let i = Tensor::arange_start_step(0, self.d, 2, (Kind::Float, device));
        let freq = (i * (-(10_000f64.ln()) / self.d as f64)).exp().unsqueeze(0);
        let ang = pos * freq;
        Tensor::stack(&[ang.sin(), ang.cos()], 2).view([len, self.d])
    }

    fn forward(&self, seq: &Tensor, ctx: &Tensor, fut: &Tensor, emb: Option<&Tensor>) -> Tensor {
        let (h, f) = (seq.size()[1], fut.size()[1]);
        let dev = seq.device();
        let shared = match (&self.emb, emb) {
            (Some(lin), Some(e)) => self.ctx.forward(ctx) + lin.forward(e),
            _ => self.ctx.forward(ctx),
        }
        .unsqueeze(1);
        let mut x = self.enc_in.forward(seq) + self.positions(0, h, dev) + &shared;
        for b in &self.enc {
            x = b.forward(&x, None, false);
        }
        let mut y = self.dec_in.forward(fut) + self.positions(h, f, dev) + &shared;
        for b in &self.dec {
            y = b.forward(&y, Some(&x), true);
        }
        self.out.forward(&y)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn norm() -> Normaliser {
        Normaliser {
            feat_mean: vec![0.0; N_FEAT],
            feat_std: vec![1.0; N_FEAT],
            delta_mean: vec![0.0; POSE_LEN],
            delta_std: vec![1.0; POSE_LEN],
            target_std: vec![1.0; POSE_LEN],
        }
    }

    #[test]
    fn shapes_and_causality() {
        tch::manual_seed(1);
        for (cfg, emb) in [
            (NetConfig::gru(), None),
            (NetConfig::gru(), Some(128)),
            (NetConfig::informer(), None),
            (NetConfig::informer(), Some(128)),
        ] {
            let vs = nn::VarStore::new(Device::Cpu);
            let net = DynamicsNet::new(&vs.root(), &cfg, &norm(), emb);
            let x = NetInput {
                hist: Tensor::randn([3, 10, N_FEAT as i64], (Kind::Float, Device::Cpu)),
                fut: Tensor::randn([3, 6, 2], (Kind::Float, Device::Cpu)),
                emb: emb.map(|d| Tensor::randn([3, d], (Kind::Float, Device::Cpu))),
            };
            let y = net.forward(&x).unwrap();
            assert_eq!(y.size(), vec![3, 6, 7]);
            // A later action never changes an earlier step (rollout GRU, causal decoder).
            let fut2 = x.fut.copy();
            let _ = fut2.narrow(1, 5, 1).fill_(9.0);
            let y2 = net
                .forward(&NetInput {
                    hist: x.hist.shallow_clone(),
                    fut: fut2,
                    emb: x.emb.as_ref().map(|e| e.shallow_clone()),
                })
                .unwrap();
            let early = (y.narrow(1, 0, 5) - y2.narrow(1, 0, 5))
                .abs()
                .max()
                .double_value(&[]);
            assert!(early < 1e-5, "{cfg:?}: {early}");
        }
    }
}
