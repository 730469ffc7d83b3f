//! Informer (Zhou et al., AAAI 2021) as Informer2020 builds it, in the copy the MCRL4OR
//! authors ship (github.com/1uciusy/CLIP4OR, branch MCRL4OR, `Informer2020/models/`), written
//! anew in tch with the same module tree, so that its state dict maps one to one (names,
//! shapes, buffers; `tests/parity/models.py` is the PyTorch reference and
//! `dynamics/tests/informer_parity.rs` checks outputs and gradients against it).
//!
//! - `DataEmbedding`: a circular-padded Conv1d(k 3) over the channels (`value_embedding`), plus
//!   the fixed sinusoidal table `position_embedding.pe` (a buffer of `max_len` rows), then
//!   dropout. The authors' copy also builds `temporal_embedding.seq_embed` (an Embedding of 160
//!   rows) and leaves it out of the forward pass (`embed.py` line 126); it is built here too,
//!   unused, so their checkpoints load.
//! - `ProbAttention` (ProbSparse self-attention): per query the sparsity measurement
//!   M(q, K) = max_j(q·k_j) − Σ_j(q·k_j)/L_K over `factor·⌈ln L_K⌉` sampled keys, the top
//!   `factor·⌈ln L_Q⌉` queries attend to all keys (scaled dot product), the lazy ones get the
//!   mean of V (unmasked) or its cumulative sum (masked, the decoder's self-attention). The
//!   sampled key indices come from a [`KeySampler`] (seeded, or fixed by a test).
//! - `FullAttention`: scaled dot-product attention, causal when masked.
//! - `AttentionLayer`: query/key/value/out projections with `d_model / n_heads` (floor) per
//!   head; `mix` reinterprets the (B, H, L, D) context as (B, L, H·D) as theirs does.
//! - `EncoderLayer` / `DecoderLayer`: post-norm residual blocks with a kernel-1 Conv1d
//!   feed-forward; `ConvLayer` (distilling): Conv1d(k 3, circular) → BatchNorm1d → ELU →
//!   MaxPool1d(3, stride 2, pad 1) between encoder layers; final LayerNorms; `projection`.
//! - The authors' additions: `pretrain_sensor_map` / `pretrain_vision_map`, (1, seq_len, 1)
//!   per-token scales of a frozen MCRL4OR feature added to the embedded encoder tokens
//!   (`model.py` lines 65–90). Only the sensor one is used here (there are no vision features).
//!
//! The decoder is Informer's generative one: its input is `label_len` known steps followed by
//! the `pred_len` steps to predict, and the last `pred_len` outputs are the prediction.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use tch::nn::{self, Module, ModuleT};
use tch::{Device, Kind, Tensor};

use crate::error::DynError;

/// Self-attention of the encoder and of the decoder (`attn`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AttnKind {
    /// ProbSparse (`'prob'`).
    Prob,
    /// Full (`'full'`).
    Full,
}

/// The feed-forward activation (`activation`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Activation {
    Gelu,
    Relu,
}

/// Informer's constructor arguments, named as Informer2020 names them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct InformerConfig {
    pub enc_in: i64,
    pub dec_in: i64,
    pub c_out: i64,
    /// Encoder tokens (also the length of the per-token feature scales).
    pub seq_len: i64,
    /// Known decoder steps in front of the predicted ones (the start token).
    pub label_len: i64,
    /// Predicted steps (Informer2020's `out_len`).
    pub pred_len: i64,
    pub factor: i64,
    pub d_model: i64,
    pub n_heads: i64,
    pub e_layers: i64,
    pub d_layers: i64,
    pub d_ff: i64,
    pub dropout: f64,
    pub attn: AttnKind,
    pub activation: Activation,
    pub distil: bool,
    pub mix: bool,
    /// Rows of the positional table (`PositionalEmbedding(max_len=5000)`).
    pub max_len: i64,
    /// Rows of the unused `UnixEmbedding` (160).
    pub temporal_size: i64,
}

impl InformerConfig {
    /// The MCRL4OR authors' configuration (`exp.py` lines 46–47: `enc_in=27, dec_in=2,
    /// c_out=7, seq_len=40, label_len=0, out_len=20, factor=4, d_model=128, n_heads=9,
    /// d_ff=128, dropout=0.0`), the rest Informer2020's defaults (`model.py` lines 11–14:
    /// `e_layers=3, d_layers=2, attn='prob', activation='gelu', distil=True, mix=True`), for a
    /// window of `seq_len` history and `pred_len` future steps.
    pub fn authors(seq_len: i64, pred_len: i64) -> Self {
        Self {
            enc_in: 27,
            dec_in: 2,
            c_out: 7,
            seq_len,
            label_len: 0,
            pred_len,
            factor: 4,
            d_model: 128,
            n_heads: 9,
            e_layers: 3,
            d_layers: 2,
            d_ff: 128,
            dropout: 0.0,
            attn: AttnKind::Prob,
            activation: Activation::Gelu,
            distil: true,
            mix: true,
            max_len: 5000,
            temporal_size: 160,
        }
    }

    /// Checks the sizes fit together, in sentences.
    pub fn validate(&self) -> Result<(), DynError> {
        let bad = |m: String| Err(DynError::Config(m));
        for (name, v) in [
            ("enc_in", self.enc_in),
            ("dec_in", self.dec_in),
            ("c_out", self.c_out),
            ("seq_len", self.seq_len),
            ("pred_len", self.pred_len),
            ("factor", self.factor),
            ("n_heads", self.n_heads),
            ("e_layers", self.e_layers),
            ("d_layers", self.d_layers),
            ("d_ff", self.d_ff),
        ] {
            if v < 1 {
                return bad(format!("the Informer's {name} must be at least 1, got {v}"));
            }
        }
        if self.label_len < 0 {
            return bad(format!(
                "the Informer's label_len cannot be negative, got {}",
                self.label_len
            ));
        }
        if self.d_model < 2 || self.d_model % 2 != 0 {
            return bad(format!(
                "the Informer's d_model must be even (its sinusoidal tables pair sines and cosines), got {}",
                self.d_model
            ));
        }
        if self.d_model / self.n_heads < 1 {
            return bad(format!(
                "the Informer's d_model {} leaves no width for each of its {} heads",
                self.d_model, self.n_heads
            ));
        }
        let longest = self.seq_len.max(self.label_len + self.pred_len);
        if longest > self.max_len {
            return bad(format!(
                "the Informer's positional table has {} rows, fewer than its {longest} tokens",
                self.max_len
            ));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return bad(format!(
                "the Informer's dropout must lie in [0, 1), got {}",
                self.dropout
            ));
        }
        Ok(())
    }
}

enum Sampling {
    Seeded(Box<ChaCha8Rng>),
    Fixed(HashMap<String, Tensor>),
}

/// Where ProbSparse attention gets its sampled key indices: `(L_Q, U)` indices in `[0, L_K)`
/// per call, the same for every batch element and head (as `torch.randint(L_K, (L_Q, U))`).
/// Seeded: a ChaCha8 stream, so a run is reproducible; fixed: one tensor per attention module,
/// named by its path (a parity test passes PyTorch's).
#[derive(Clone)]
pub struct KeySampler(Arc<Mutex<Sampling>>);

impl std::fmt::Debug for KeySampler {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("KeySampler")
    }
}

impl KeySampler {
    pub fn seeded(seed: u64) -> Self {
        Self(Arc::new(Mutex::new(Sampling::Seeded(Box::new(
            ChaCha8Rng::seed_from_u64(seed),
        )))))
    }

    pub fn fixed(samples: HashMap<String, Tensor>) -> Self {
        Self(Arc::new(Mutex::new(Sampling::Fixed(samples))))
    }

    /// Restarts the seeded stream (prediction starts every run from the same seed).
    pub fn reseed(&self, seed: u64) {
        let mut s = self.0.lock().unwrap_or_else(|e| e.into_inner());
        if let Sampling::Seeded(rng) = &mut *s {
            **rng = ChaCha8Rng::seed_from_u64(seed);
        }
    }

    fn draw(&self, name: &str, l_q: i64, l_k: i64, u: i64, device: Device) -> Tensor {
        let mut s = self.0.lock().unwrap_or_else(|e| e.into_inner());
        match &mut *s {
            Sampling::Seeded(rng) => {
                let v: Vec<i64> = (0..l_q * u).map(|_| rng.gen_range(0..l_k)).collect();
                Tensor::from_slice(&v).view([l_q, u]).to_device(device)
            }
            Sampling::Fixed(m) => match m.get(name) {
                Some(t) if t.size() == [l_q, u] => t.to_kind(Kind::Int64).to_device(device),
                // A test's fixture that does not fit is a broken test, not bad input.
                Some(t) => panic!(
                    "the fixed key samples of {name} are {:?}, the attention needs [{l_q}, {u}]",
                    t.size()
                ),
                None => panic!("the fixed key samples have none for {name}"),
            },
        }
    }
}

fn conv1d(p: nn::Path, i: i64, o: i64, k: i64, circular: bool) -> nn::Conv1D {
    let cfg = nn::ConvConfig {
        padding: (k - 1) / 2,
        padding_mode: if circular {
            nn::PaddingMode::Circular
        } else {
            nn::PaddingMode::Zeros
        },
        ..Default::default()
    };
    nn::conv1d(p, i, o, k, cfg)
}

/// (B, L, C) → (B, L, C') through a Conv1d over time.
fn conv_time(c: &nn::Conv1D, x: &Tensor) -> Tensor {
    c.forward(&x.transpose(-1, 1)).transpose(-1, 1)
}

/// `DataEmbedding`: token conv + fixed positions (+ the unused temporal table), dropout.
struct DataEmbedding {
    value: nn::Conv1D,
    pe: Tensor,
    dropout: f64,
}

fn sinusoid(rows: i64, d: i64) -> Tensor {
    let pos = Tensor::arange(rows, (Kind::Float, Device::Cpu)).unsqueeze(1);
    let div = (Tensor::arange_start_step(0, d, 2, (Kind::Float, Device::Cpu))
        * (-(10_000f64.ln()) / d as f64))
        .exp();
    let ang = &pos * div.unsqueeze(0);
    Tensor::stack(&[ang.sin(), ang.cos()], 2).view([rows, d])
}

impl DataEmbedding {
    fn new(p: nn::Path, c_in: i64, cfg: &InformerConfig) -> Self {
        let d = cfg.d_model;
        let vp = &p / "value_embedding";
        // kaiming_normal_(mode='fan_in', nonlinearity='leaky_relu'): std √2 / √(3·c_in).
        let value = nn::conv1d(
            &vp / "tokenConv",
            c_in,
            d,
            3,
            nn::ConvConfig {
                padding: 1,
                padding_mode: nn::PaddingMode::Circular,
                ws_init: nn::Init::Randn {
                    mean: 0.0,
                    stdev: (2.0 / (3 * c_in) as f64).sqrt(),
                },
                ..Default::default()
            },
        );
        let pe = (&p / "position_embedding").add(
            "pe",
            sinusoid(cfg.max_len, d).unsqueeze(0).to_device(p.device()),
            false,
        );
        let _unused = nn::embedding(
            &p / "temporal_embedding" / "seq_embed",
            cfg.temporal_size,
            d,
            Default::default(),
        );
        Self {
            value,
            pe,
            dropout: cfg.dropout,
        }
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        let l = x.size()[1];
        (conv_time(&self.value, x) + self.pe.narrow(1, 0, l)).dropout(self.dropout, train)
    }
}

/// Which inner attention an `AttentionLayer` wraps.
enum Inner {
    Prob { factor: i64, sampler: KeySampler },
    Full { dropout: f64 },
}

struct AttentionLayer {
    q: nn::Linear,
    k: nn::Linear,
    v: nn::Linear,
    o: nn::Linear,
    heads: i64,
    mix: bool,
    masked: bool,
    inner: Inner,
    /// The inner attention's path, naming its fixed key samples.
    name: String,
}

fn linear(p: nn::Path, i: i64, o: i64) -> nn::Linear {
    nn::linear(p, i, o, Default::default())
}

impl AttentionLayer {
    fn new(p: nn::Path, cfg: &InformerConfig, masked: bool, mix: bool, inner: Inner) -> Self {
        let (d, h) = (cfg.d_model, cfg.n_heads);
        let dh = d / h;
        Self {
            q: linear(&p / "query_projection", d, dh * h),
            k: linear(&p / "key_projection", d, dh * h),
            v: linear(&p / "value_projection", d, dh * h),
            o: linear(&p / "out_projection", dh * h, d),
            heads: h,
            mix,
            masked,
            inner,
            name: p.path("inner_attention"),
        }
    }

    fn forward_t(&self, xq: &Tensor, xkv: &Tensor, train: bool) -> Tensor {
        let (b, l) = (xq.size()[0], xq.size()[1]);
        let s = xkv.size()[1];
        let q = self.q.forward(xq).view([b, l, self.heads, -1]);
        let k = self.k.forward(xkv).view([b, s, self.heads, -1]);
        let v = self.v.forward(xkv).view([b, s, self.heads, -1]);
        // (B, L, H, D) from either inner attention.
        let out = match &self.inner {
            Inner::Full { dropout } => full_attention(&q, &k, &v, self.masked, *dropout, train),
            Inner::Prob { factor, sampler } => {
                prob_attention(&q, &k, &v, self.masked, *factor, sampler, &self.name)
            }
        };
        let out = if self.mix {
            out.transpose(2, 1).contiguous()
        } else {
            out.contiguous()
        };
        self.o.forward(&out.view([b, l, -1]))
    }
}

/// `FullAttention` on (B, L, H, E) queries and (B, S, H, E) keys/values → (B, L, H, D).
fn full_attention(q: &Tensor, k: &Tensor, v: &Tensor, masked: bool, p: f64, train: bool) -> Tensor {
    let (l, e) = (q.size()[1], q.size()[3]);
    let mut scores = q.transpose(1, 2).matmul(&k.permute([0, 2, 3, 1]));
    if masked {
        let mask = Tensor::ones([l, l], (Kind::Bool, q.device())).triu(1);
        scores = scores.masked_fill(&mask, f64::NEG_INFINITY);
    }
    let a = (scores * (1.0 / (e as f64).sqrt()))
        .softmax(-1, Kind::Float)
        .dropout(p, train);
    a.matmul(&v.transpose(1, 2)).transpose(1, 2)
}

/// `factor · ⌈ln n⌉`, at most `n` (Informer2020's `U_part` and `u`).
fn sparse_count(factor: i64, n: i64) -> i64 {
    let c = factor * (n as f64).ln().ceil() as i64;
    c.min(n)
}

/// `ProbAttention` on (B, L_Q, H, E) queries and (B, L_K, H, E) keys/values → (B, L_Q, H, D).
fn prob_attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    masked: bool,
    factor: i64,
    sampler: &KeySampler,
    name: &str,
) -> Tensor {
    let q = q.transpose(2, 1);
    let k = k.transpose(2, 1);
    let v = v.transpose(2, 1);
    let (b, h, l_q, e) = (q.size()[0], q.size()[1], q.size()[2], q.size()[3]);
    let (l_k, dv) = (k.size()[2], v.size()[3]);
    let u_part = sparse_count(factor, l_k);
    let u = sparse_count(factor, l_q);
    let sample = sampler.draw(name, l_q, l_k, u_part, q.device());
    // The top-u queries by M(q, K) over the sampled keys: indices only, so no gradient.
    let top = tch::no_grad(|| {
        let k_sample = k
            .index_select(2, &sample.view([-1]))
            .view([b, h, l_q, u_part, e]);
        let qk = q
            .unsqueeze(-2)
            .matmul(&k_sample.transpose(-2, -1))
            .squeeze_dim(-2);
        let m = qk.amax([-1].as_slice(), false)
            - qk.sum_dim_intlist(-1, false, Kind::Float) / l_k as f64;
        m.topk(u, -1, true, false).1
    });
    let q_reduce = q.gather(2, &top.unsqueeze(-1).expand([b, h, u, e], false), false);
    let mut scores = q_reduce.matmul(&k.transpose(-2, -1)) * (1.0 / (e as f64).sqrt());
    let context = if masked {
        // ProbMask: query i sees keys j ≤ i.
        let j = Tensor::arange(l_k, (Kind::Int64, q.device())).view([1, 1, 1, l_k]);
        scores = scores.masked_fill(&j.gt_tensor(&top.unsqueeze(-1)), f64::NEG_INFINITY);
        v.cumsum(-2, Kind::Float)
    } else {
        v.mean_dim(-2, true, Kind::Float)
            .expand([b, h, l_q, dv], false)
    };
    let att = scores.softmax(-1, Kind::Float).matmul(&v);
    let idx = top.unsqueeze(-1).expand([b, h, u, dv], false);
    context.scatter(2, &idx, &att).transpose(2, 1)
}

struct FeedForward {
    conv1: nn::Conv1D,
    conv2: nn::Conv1D,
    act: Activation,
    dropout: f64,
}

impl FeedForward {
    fn new(p: &nn::Path, cfg: &InformerConfig) -> Self {
        Self {
            conv1: conv1d(p / "conv1", cfg.d_model, cfg.d_ff, 1, false),
            conv2: conv1d(p / "conv2", cfg.d_ff, cfg.d_model, 1, false),
            act: cfg.activation,
            dropout: cfg.dropout,
        }
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        let y = conv_time(&self.conv1, x);
        let y = match self.act {
            Activation::Gelu => y.gelu("none"),
            Activation::Relu => y.relu(),
        };
        conv_time(&self.conv2, &y.dropout(self.dropout, train)).dropout(self.dropout, train)
    }
}

fn layer_norm(p: nn::Path, d: i64) -> nn::LayerNorm {
    nn::layer_norm(p, vec![d], Default::default())
}

fn self_attention_inner(cfg: &InformerConfig, sampler: &KeySampler) -> Inner {
    match cfg.attn {
        AttnKind::Prob => Inner::Prob {
            factor: cfg.factor,
            sampler: sampler.clone(),
        },
        AttnKind::Full => Inner::Full {
            dropout: cfg.dropout,
        },
    }
}

/// `EncoderLayer`: self-attention, then the feed-forward, each residual and post-norm.
fn encoder_layer(p: nn::Path, cfg: &InformerConfig, sampler: &KeySampler) -> nn::FuncT<'static> {
    let att = AttentionLayer::new(
        &p / "attention",
        cfg,
        false,
        false,
        self_attention_inner(cfg, sampler),
    );
    let ff = FeedForward::new(&p, cfg);
    let norm1 = layer_norm(&p / "norm1", cfg.d_model);
    let norm2 = layer_norm(&p / "norm2", cfg.d_model);
    let dropout = cfg.dropout;
    nn::func_t(move |x, train| {
        let x = (x + att.forward_t(x, x, train).dropout(dropout, train)).apply(&norm1);
        (&x + ff.forward_t(&x, train)).apply(&norm2)
    })
}

/// `ConvLayer` (self-attention distilling): halves the sequence.
fn conv_layer(p: nn::Path, d: i64) -> nn::SequentialT {
    let conv = conv1d(&p / "downConv", d, d, 3, true);
    let norm = batch_norm(&(&p / "norm"), d);
    nn::seq_t()
        .add_fn(|x| x.permute([0, 2, 1]))
        .add(conv)
        .add(norm)
        .add_fn(|x| x.elu())
        .add_fn(|x| x.max_pool1d([3], [2], [1], [1], false))
        .add_fn(|x| x.transpose(1, 2))
}

/// BatchNorm1d with PyTorch's `num_batches_tracked` buffer, counted in training.
fn batch_norm(p: &nn::Path, d: i64) -> nn::FuncT<'static> {
    let bn = nn::batch_norm1d(p, d, Default::default());
    let count = p.add(
        "num_batches_tracked",
        Tensor::zeros([], (Kind::Int64, p.device())),
        false,
    );
    nn::func_t(move |x, train| {
        if train {
            let mut c = count.shallow_clone();
            tch::no_grad(|| c += 1);
        }
        bn.forward_t(x, train)
    })
}

/// `Encoder`: attention layers with distilling between them (when asked), then a LayerNorm.
fn encoder(p: nn::Path, cfg: &InformerConfig, sampler: &KeySampler) -> nn::SequentialT {
    let mut seq = nn::seq_t();
    for i in 0..cfg.e_layers {
        seq = seq.add(encoder_layer(&p / "attn_layers" / i, cfg, sampler));
        if cfg.distil && i + 1 < cfg.e_layers {
            seq = seq.add(conv_layer(&p / "conv_layers" / i, cfg.d_model));
        }
    }
    seq.add(layer_norm(&p / "norm", cfg.d_model))
}

struct DecoderLayer {
    self_att: AttentionLayer,
    cross: AttentionLayer,
    ff: FeedForward,
    norms: [nn::LayerNorm; 3],
    dropout: f64,
}

impl DecoderLayer {
    fn new(p: nn::Path, cfg: &InformerConfig, sampler: &KeySampler) -> Self {
        let d = cfg.d_model;
        Self {
            self_att: AttentionLayer::new(
                &p / "self_attention",
                cfg,
                true,
                cfg.mix,
                self_attention_inner(cfg, sampler),
            ),
            cross: AttentionLayer::new(
                &p / "cross_attention",
                cfg,
                false,
                false,
                Inner::Full {
                    dropout: cfg.dropout,
                },
            ),
            ff: FeedForward::new(&p, cfg),
            norms: [
                layer_norm(&p / "norm1", d),
                layer_norm(&p / "norm2", d),
                layer_norm(&p / "norm3", d),
            ],
            dropout: cfg.dropout,
        }
    }

    fn forward_t(&self, x: &Tensor, cross: &Tensor, train: bool) -> Tensor {
        let p = self.dropout;
        let x = (x + self.self_att.forward_t(x, x, train).dropout(p, train)).apply(&self.norms[0]);
        let x =
            (&x + self.cross.forward_t(&x, cross, train).dropout(p, train)).apply(&self.norms[1]);
        (&x + self.ff.forward_t(&x, train)).apply(&self.norms[2])
    }
}

/// The whole model. Build it with [`Informer::new`] on a path; its variables are named as
/// Informer2020's state dict names them.
pub struct Informer {
    cfg: InformerConfig,
    enc_embedding: DataEmbedding,
    dec_embedding: DataEmbedding,
    encoder: nn::SequentialT,
    decoder: Vec<DecoderLayer>,
    decoder_norm: nn::LayerNorm,
    projection: nn::Linear,
    pretrain_sensor_map: Tensor,
    sampler: KeySampler,
}

impl std::fmt::Debug for Informer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Informer({:?})", self.cfg)
    }
}

impl Informer {
    pub fn new(p: &nn::Path, cfg: &InformerConfig, sampler: KeySampler) -> Result<Self, DynError> {
        cfg.validate()?;
        let scale = |name: &str| {
            p.randn(
                name,
                &[1, cfg.seq_len, 1],
                0.0,
                1.0 / (cfg.seq_len as f64).sqrt(),
            )
        };
        let _unused_vision_map = scale("pretrain_vision_map");
        let pretrain_sensor_map = scale("pretrain_sensor_map");
        let dec = p / "decoder";
        Ok(Self {
            enc_embedding: DataEmbedding::new(p / "enc_embedding", cfg.enc_in, cfg),
            dec_embedding: DataEmbedding::new(p / "dec_embedding", cfg.dec_in, cfg),
            encoder: encoder(p / "encoder", cfg, &sampler),
            decoder: (0..cfg.d_layers)
                .map(|i| DecoderLayer::new(&dec / "layers" / i, cfg, &sampler))
                .collect(),
            decoder_norm: layer_norm(&dec / "norm", cfg.d_model),
            projection: linear(p / "projection", cfg.d_model, cfg.c_out),
            pretrain_sensor_map,
            sampler,
            cfg: cfg.clone(),
        })
    }

    pub fn config(&self) -> &InformerConfig {
        &self.cfg
    }

    pub fn sampler(&self) -> &KeySampler {
        &self.sampler
    }

    /// `x_enc` (B, seq_len, enc_in), `x_dec` (B, label_len + pred_len, dec_in), the frozen
    /// sensor feature (B, d_model) when there is one, and `tokens`, a (B, d_model) term added
    /// to every embedded token of both (not Informer2020's: the caller's per-sample context).
    /// Returns the last `pred_len` steps, (B, pred_len, c_out).
    pub fn forward_t(
        &self,
        x_enc: &Tensor,
        x_dec: &Tensor,
        sensor: Option<&Tensor>,
        tokens: Option<&Tensor>,
        train: bool,
    ) -> Result<Tensor, DynError> {
        let c = &self.cfg;
        let shape = |t: &Tensor, want: [i64; 2], what: &str| match t.size().as_slice() {
            [_, l, ch] if [*l, *ch] == want => Ok(()),
            s => Err(DynError::Input(format!(
                "the Informer's {what} must be (batch, {}, {}), got {s:?}",
                want[0], want[1]
            ))),
        };
        shape(x_enc, [c.seq_len, c.enc_in], "encoder input")?;
        shape(x_dec, [c.label_len + c.pred_len, c.dec_in], "decoder input")?;
        let enc = self.enc_embedding.forward_t(x_enc, train);
        let dec = self.dec_embedding.forward_t(x_dec, train);
        // Out of place throughout: autograd keeps the embeddings.
        let (enc, dec) = match tokens {
            Some(t) => {
                let t = t.unsqueeze(1);
                (&enc + &t, &dec + &t)
            }
            None => (enc, dec),
        };
        let enc = match sensor {
            Some(s) if s.size().as_slice() != [x_enc.size()[0], c.d_model] => {
                return Err(DynError::Input(format!(
                    "the frozen feature added to the Informer's tokens must be (batch, {}), got {:?}",
                    c.d_model,
                    s.size()
                )))
            }
            Some(s) => &enc + s.unsqueeze(1) * &self.pretrain_sensor_map,
            None => enc,
        };
        let enc = self.encoder.forward_t(&enc, train);
        let mut y = dec;
        for layer in &self.decoder {
            y = layer.forward_t(&y, &enc, train);
        }
        let y = self.projection.forward(&y.apply(&self.decoder_norm));
        Ok(y.narrow(1, c.label_len, c.pred_len))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small(attn: AttnKind) -> InformerConfig {
        InformerConfig {
            seq_len: 16,
            label_len: 2,
            pred_len: 6,
            factor: 1,
            d_model: 8,
            n_heads: 3,
            e_layers: 2,
            d_layers: 1,
            d_ff: 16,
            attn,
            max_len: 32,
            ..InformerConfig::authors(16, 6)
        }
    }

    #[test]
    fn shapes_counts_and_checks() {
        assert_eq!(sparse_count(4, 40), 16);
        assert_eq!(sparse_count(4, 20), 12);
        assert_eq!(sparse_count(4, 5), 5);
        for attn in [AttnKind::Prob, AttnKind::Full] {
            tch::manual_seed(3);
            let vs = nn::VarStore::new(Device::Cpu);
            let net = Informer::new(&vs.root(), &small(attn), KeySampler::seeded(1)).unwrap();
            let x = Tensor::randn([2, 16, 27], (Kind::Float, Device::Cpu));
            let d = Tensor::randn([2, 8, 2], (Kind::Float, Device::Cpu));
            let s = Tensor::randn([2, 8], (Kind::Float, Device::Cpu));
            let y = net.forward_t(&x, &d, Some(&s), None, false).unwrap();
            assert_eq!(y.size(), [2, 6, 7]);
            let err = net
                .forward_t(&x.narrow(1, 0, 10), &d, None, None, false)
                .unwrap_err()
                .to_string();
            assert!(err.contains("encoder input"), "{err}");
        }
        let mut bad = small(AttnKind::Prob);
        bad.d_model = 7;
        assert!(bad.validate().unwrap_err().to_string().contains("even"));
    }

    #[test]
    fn names_follow_informer2020() {
        let vs = nn::VarStore::new(Device::Cpu);
        let _net =
            Informer::new(&vs.root(), &small(AttnKind::Prob), KeySampler::seeded(0)).unwrap();
        let vars = vs.variables();
        for (k, shape) in [
            (
                "enc_embedding.value_embedding.tokenConv.weight",
                vec![8, 27, 3],
            ),
            ("enc_embedding.position_embedding.pe", vec![1, 32, 8]),
            (
                "dec_embedding.temporal_embedding.seq_embed.weight",
                vec![160, 8],
            ),
            (
                "encoder.attn_layers.0.attention.query_projection.weight",
                vec![6, 8],
            ),
            ("encoder.attn_layers.1.conv2.weight", vec![8, 16, 1]),
            ("encoder.conv_layers.0.norm.num_batches_tracked", vec![]),
            (
                "decoder.layers.0.cross_attention.out_projection.weight",
                vec![8, 6],
            ),
            ("decoder.layers.0.norm3.bias", vec![8]),
            ("pretrain_sensor_map", vec![1, 16, 1]),
        ] {
            let t = vars.get(k).unwrap_or_else(|| panic!("no {k}"));
            assert_eq!(t.size(), shape, "{k}");
        }
        assert!(!vars.contains_key("encoder.conv_layers.1.downConv.weight"));
    }
}
