//! Encoders of a sensor window (state: 25 channels, action: 2), input (B, T, C) → (B, d):
//!
//! - [`RefSensorCnn`], the MCRL4OR authors' `Sensor1DCNN` (`--arch reference`, SPEC §6): four
//!   stages, each a GroupNorm whose channel axis is the *time* axis of the (B, T, C) window
//!   (4 groups over 240, 48 and 12 steps, 1 group over 3), then a Conv1d over time with GELU and
//!   average pooling; it sees windows normalised by [`normalise_window`] (their `exp.py`).
//! - [`Imu2clip`], IMU2CLIP's published encoder (`MW2StackRNNPooling`, `--arch paper`): an input
//!   GroupNorm with one group per channel (the paper's instance normalisation of the input),
//!   three blocks of dilated Conv1d (no bias) → MaxPool(3), GroupNorm(4, 32), and a GRU whose
//!   last hidden state is the output. See trainer/README.md for its two forced deviations.
//!
//! Both left-pad shorter windows to 240 steps by repeating the first step (paper appendix).
//! The projectors of both architectures are here too. Variable names are those of the
//! published PyTorch modules (`gn1`, `block1.0`, … / `net.0`, `net.1.net.0`, …, `net.5.*`).

use tch::nn::{self, ModuleT, RNN};
use tch::Tensor;

use mcrl_schemas::channels::WINDOW_FRAMES;

/// Conv width of IMU2CLIP's blocks (its `input_dim`).
pub const IMU2CLIP_WIDTH: i64 = 32;

/// Per sample and channel over time: `(x − mean) / max(std, 1)` with the unbiased std, the
/// reference training script's normalisation of the 27 sensor channels.
pub fn normalise_window(xs: &Tensor) -> Tensor {
    // torch.std_mean, as their script calls it (one pass: bit-equal to theirs).
    let (std, mean) = xs.std_mean_correction(1, 1, true);
    (xs - mean) / std.clamp_min(1.0)
}

/// (B, T, C) → (B, 240, C): shorter windows get copies of their first step in front, longer
/// ones keep their last 240 steps.
pub fn left_pad(xs: &Tensor) -> Tensor {
    let t = xs.size()[1];
    let want = WINDOW_FRAMES as i64;
    if t == want {
        return xs.shallow_clone();
    }
    if t > want {
        return xs.narrow(1, t - want, want);
    }
    let first = xs.narrow(1, 0, 1).expand([-1, want - t, -1], false);
    Tensor::cat(&[first, xs.shallow_clone()], 1)
}

fn conv(p: nn::Path, i: i64, o: i64, k: i64, cfg: nn::ConvConfig) -> nn::Conv1D {
    nn::conv1d(p, i, o, k, cfg)
}

fn gn(p: nn::Path, groups: i64, ch: i64) -> nn::GroupNorm {
    nn::group_norm(p, groups, ch, Default::default())
}

/// The authors' Sensor1DCNN; see the module doc.
#[derive(Debug)]
pub struct RefSensorCnn {
    norms: Vec<nn::GroupNorm>,
    convs: Vec<nn::Conv1D>,
}

impl RefSensorCnn {
    pub fn new(p: &nn::Path, in_ch: i64, d: i64) -> Self {
        let t = WINDOW_FRAMES as i64;
        let replicate = |k: i64| nn::ConvConfig {
            padding: (k - 1) / 2,
            padding_mode: nn::PaddingMode::Replicate,
            ..Default::default()
        };
        Self {
            norms: vec![
                gn(p / "gn1", 4, t),
                gn(p / "gn2", 4, t / 5),
                gn(p / "gn3", 4, t / 20),
                gn(p / "gn4", 1, t / 80),
            ],
            convs: vec![
                conv(p / "block1" / "0", in_ch, d, 11, replicate(11)),
                conv(p / "block2" / "0", d, d, 5, replicate(5)),
                conv(p / "block3" / "0", d, d, 5, replicate(5)),
                conv(p / "block4" / "0", d, d, 3, Default::default()),
            ],
        }
    }
}

impl ModuleT for RefSensorCnn {
    fn forward_t(&self, xs: &Tensor, _train: bool) -> Tensor {
        let pools = [5, 4, 4];
        let mut x = left_pad(xs);
        for (i, (norm, conv)) in self.norms.iter().zip(&self.convs).enumerate() {
            // The norm sees (B, T, C): its channels are the time steps.
            let y = x.apply(norm).transpose(1, 2).apply(conv).gelu("none");
            let y = match pools.get(i) {
                Some(&k) => y.avg_pool1d(k, k, 0, false, true),
                None => y,
            };
            x = y.transpose(1, 2);
        }
        x.flatten(1, -1)
    }
}

/// IMU2CLIP's encoder; see the module doc.
#[derive(Debug)]
pub struct Imu2clip {
    norm0: nn::GroupNorm,
    convs: Vec<nn::Conv1D>,
    norm4: nn::GroupNorm,
    gru: nn::GRU,
}

impl Imu2clip {
    pub fn new(p: &nn::Path, in_ch: i64, d: i64) -> Self {
        let w = IMU2CLIP_WIDTH;
        let dilated = nn::ConvConfig {
            dilation: 2,
            bias: false,
            ..Default::default()
        };
        let net = p / "net";
        Self {
            norm0: gn(&net / "0", in_ch, in_ch),
            convs: vec![
                conv(&net / "1" / "net" / "0", in_ch, w, 10, dilated),
                conv(&net / "2" / "net" / "0", w, w, 5, dilated),
                conv(&net / "3" / "net" / "0", w, w, 5, dilated),
            ],
            norm4: gn(&net / "4", 4, w),
            gru: nn::gru(
                &net / "5",
                w,
                d,
                nn::RNNConfig {
                    batch_first: true,
                    ..Default::default()
                },
            ),
        }
    }
}

impl ModuleT for Imu2clip {
    fn forward_t(&self, xs: &Tensor, _train: bool) -> Tensor {
        let mut x = left_pad(xs).transpose(1, 2).apply(&self.norm0);
        for conv in &self.convs {
            x = x.apply(conv).max_pool1d(3, 3, 0, 1, false);
        }
        // The GRU runs over the remaining time steps: (B, 32, T') → (B, T', 32).
        let x = x.apply(&self.norm4).transpose(1, 2);
        let (_, state) = self.gru.seq(&x);
        state.0.get(-1)
    }
}

/// The reference projector (their `get_proj`): Linear → BN → GELU → Linear → BN → GELU →
/// Linear, names as a PyTorch `nn.Sequential` (`0`, `1`, `3`, `4`, `6`).
pub fn ref_projector(p: &nn::Path, dim: i64) -> nn::SequentialT {
    let bn = |q: nn::Path| {
        nn::batch_norm1d(
            q,
            dim,
            nn::BatchNormConfig {
                ws_init: nn::Init::Const(1.),
                ..Default::default()
            },
        )
    };
    nn::seq_t()
        .add(nn::linear(p / "0", dim, dim, Default::default()))
        .add(bn(p / "1"))
        .add_fn(|x| x.gelu("none"))
        .add(nn::linear(p / "3", dim, dim, Default::default()))
        .add(bn(p / "4"))
        .add_fn(|x| x.gelu("none"))
        .add(nn::linear(p / "6", dim, dim, Default::default()))
}

/// A 2-layer MLP, Linear → GELU → Linear (names `0`, `2`): the paper's vision head,
/// projectors and fusion.
pub fn mlp2(p: &nn::Path, d_in: i64, d_hidden: i64, d_out: i64) -> nn::SequentialT {
    nn::seq_t()
        .add(nn::linear(p / "0", d_in, d_hidden, Default::default()))
        .add_fn(|x| x.gelu("none"))
        .add(nn::linear(p / "2", d_hidden, d_out, Default::default()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    #[test]
    fn normalisation_is_per_sample_and_channel() {
        let x = Tensor::randn([3, 240, 4], (Kind::Float, Device::Cpu)) * 10.0 + 5.0;
        let y = normalise_window(&x);
        let m = y
            .mean_dim(1, false, Kind::Float)
            .abs()
            .max()
            .double_value(&[]);
        assert!(m < 1e-4, "mean {m}");
        // Small signals are only centred (std clamped at 1).
        let small = Tensor::randn([2, 240, 2], (Kind::Float, Device::Cpu)) * 0.1;
        let ys = normalise_window(&small);
        let diff = (&ys - (&small - small.mean_dim(1, true, Kind::Float)))
            .abs()
            .max()
            .double_value(&[]);
        assert!(diff < 1e-6);
    }

    #[test]
    fn encoders_map_windows_to_d_and_pad_short_ones() {
        tch::manual_seed(1);
        let vs = nn::VarStore::new(Device::Cpu);
        for c in [25, 2] {
            let encoders: Vec<Box<dyn ModuleT>> = vec![
                Box::new(RefSensorCnn::new(&(vs.root() / format!("r{c}")), c, 128)),
                Box::new(Imu2clip::new(&(vs.root() / format!("i{c}")), c, 128)),
            ];
            for enc in encoders {
                let x = Tensor::randn([3, 240, c], (Kind::Float, Device::Cpu));
                assert_eq!(enc.forward_t(&x, true).size(), vec![3, 128]);
                // A short window equals the long one made by repeating its first step.
                let short = x.narrow(1, 40, 200);
                let long =
                    Tensor::cat(&[short.narrow(1, 0, 1).repeat([1, 40, 1]), short.copy()], 1);
                let d = (enc.forward_t(&short, false) - enc.forward_t(&long, false))
                    .abs()
                    .max()
                    .double_value(&[]);
                assert_eq!(d, 0.0);
            }
        }
        let names: Vec<String> = vs.variables().into_keys().collect();
        for want in [
            "r25.gn1.weight",
            "r25.gn4.bias",
            "r25.block1.0.weight",
            "r25.block4.0.bias",
            "i25.net.0.weight",
            "i25.net.1.net.0.weight",
            "i25.net.4.bias",
            "i25.net.5.weight_ih_l0",
            "i25.net.5.bias_hh_l0",
        ] {
            assert!(names.iter().any(|n| n == want), "missing {want}");
        }
        assert!(!names.iter().any(|n| n == "i25.net.1.net.0.bias"));
        let proj = ref_projector(&(vs.root() / "proj"), 128);
        let x = Tensor::randn([4, 128], (Kind::Float, Device::Cpu));
        assert_eq!(proj.forward_t(&x, true).size(), vec![4, 128]);
    }
}
