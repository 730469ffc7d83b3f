//! Encoders of a 240-step sensor window (state: 25 channels, action: 2): the reference code's
//! Sensor1DCNN and the paper's "IMU2CLIP-style" stacked 1D-CNN with GroupNorm (SPEC §6). Both
//! take (B, T, C) raw values, normalise each sample and channel as the reference does,
//! `(x − mean) / max(std, 1)` over time, and return (B, 128) before L2 normalisation.

use serde::{Deserialize, Serialize};
use tch::nn;
use tch::{Kind, Tensor};

use mcrl_schemas::channels::WINDOW_FRAMES;

/// Which sequence encoder the state and action branches use.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SensorEncoderKind {
    /// The reference code's Sensor1DCNN.
    Cnn1d,
    /// The paper's IMU2CLIP-style encoder: conv blocks with GroupNorm, then a GRU.
    Imu2clip,
}

impl std::str::FromStr for SensorEncoderKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "cnn1d" => Ok(Self::Cnn1d),
            "imu2clip" => Ok(Self::Imu2clip),
            o => Err(format!(
                "unknown sensor encoder `{o}` (expected cnn1d or imu2clip)"
            )),
        }
    }
}

/// Output width of both encoders.
pub const SENSOR_DIM: i64 = 128;

/// Per sample and channel: `(x − mean_t) / max(std_t, 1)`; input (B, T, C).
pub fn normalise_window(xs: &Tensor) -> Tensor {
    let mean = xs.mean_dim(1, true, Kind::Float);
    let std = xs.std_correction(1, 1, true).clamp_min(1.0);
    (xs - mean) / std
}

/// Left-pads (B, T, C) to `WINDOW_FRAMES` steps by repeating the first step.
fn left_pad(xs: &Tensor) -> Tensor {
    let t = xs.size()[1];
    let want = WINDOW_FRAMES as i64;
    if t >= want {
        return xs.narrow(1, t - want, want);
    }
    let first = xs.narrow(1, 0, 1).expand([-1, want - t, -1], false);
    Tensor::cat(&[first, xs.shallow_clone()], 1)
}

fn conv(p: nn::Path, i: i64, o: i64, k: i64, replicate: bool) -> nn::Conv1D {
    let cfg = nn::ConvConfig {
        padding: if replicate { (k - 1) / 2 } else { 0 },
        padding_mode: if replicate {
            nn::PaddingMode::Replicate
        } else {
            nn::PaddingMode::Zeros
        },
        ..Default::default()
    };
    nn::conv1d(p, i, o, k, cfg)
}

fn gn(p: nn::Path, groups: i64, ch: i64) -> nn::GroupNorm {
    nn::group_norm(p, groups, ch, Default::default())
}

/// Sensor1DCNN (reference; SPEC §6): GN(4) over the 240 time steps → Conv1d(C→128,k11,
/// replicate pad) → GELU → AvgPool(5) → GN(4) → Conv1d(k5) → GELU → AvgPool(4) → GN(4) →
/// Conv1d(k5) → GELU → AvgPool(4) → GN(1) → Conv1d(k3, no pad) → GELU → 128.
pub fn sensor_1dcnn(p: &nn::Path, in_ch: i64) -> nn::SequentialT {
    let t = WINDOW_FRAMES as i64;
    let gn0 = gn(p / "gn0", 4, t);
    let c0 = conv(p / "conv0", in_ch, SENSOR_DIM, 11, true);
    let gn1 = gn(p / "gn1", 4, SENSOR_DIM);
    let c1 = conv(p / "conv1", SENSOR_DIM, SENSOR_DIM, 5, true);
    let gn2 = gn(p / "gn2", 4, SENSOR_DIM);
    let c2 = conv(p / "conv2", SENSOR_DIM, SENSOR_DIM, 5, true);
    let gn3 = gn(p / "gn3", 1, SENSOR_DIM);
    let c3 = conv(p / "conv3", SENSOR_DIM, SENSOR_DIM, 3, false);
    nn::seq_t().add_fn(move |xs| {
        let x = left_pad(&normalise_window(xs)).apply(&gn0).transpose(1, 2);
        let x = x.apply(&c0).gelu("none").avg_pool1d(5, 5, 0, false, true);
        let x = x
            .apply(&gn1)
            .apply(&c1)
            .gelu("none")
            .avg_pool1d(4, 4, 0, false, true);
        let x = x
            .apply(&gn2)
            .apply(&c2)
            .gelu("none")
            .avg_pool1d(4, 4, 0, false, true);
        x.apply(&gn3).apply(&c3).gelu("none").flatten(1, -1)
    })
}

/// IMU2CLIP-style (after IMU2CLIP's `MW2StackRNNPooling`): three blocks of Conv1d → GroupNorm(4)
/// → ReLU → MaxPool(2) (widths 64, 128, 128), GroupNorm, a GRU over the 30 remaining steps,
/// its last hidden state → 128.
pub fn imu2clip(p: &nn::Path, in_ch: i64) -> nn::SequentialT {
    let widths = [
        (in_ch, 64, 9),
        (64, SENSOR_DIM, 5),
        (SENSOR_DIM, SENSOR_DIM, 5),
    ];
    let blocks: Vec<(nn::Conv1D, nn::GroupNorm)> = widths
        .iter()
        .enumerate()
        .map(|(i, &(ci, co, k))| {
            let b = p / format!("block{i}");
            (conv(&b / "conv", ci, co, k, true), gn(&b / "norm", 4, co))
        })
        .collect();
    let norm = gn(p / "norm", 4, SENSOR_DIM);
    let gru = nn::gru(
        p / "gru",
        SENSOR_DIM,
        SENSOR_DIM,
        nn::RNNConfig {
            batch_first: true,
            ..Default::default()
        },
    );
    nn::seq_t().add_fn(move |xs| {
        let mut x = left_pad(&normalise_window(xs)).transpose(1, 2);
        for (c, g) in &blocks {
            x = x.apply(c).apply(g).relu().max_pool1d(2, 2, 0, 1, false);
        }
        let x = x.apply(&norm).transpose(1, 2);
        let (_, state) = nn::RNN::seq(&gru, &x);
        state.0.get(-1)
    })
}

/// The encoder of the chosen kind for `in_ch` channels.
pub fn sensor_encoder(p: &nn::Path, kind: SensorEncoderKind, in_ch: i64) -> nn::SequentialT {
    match kind {
        SensorEncoderKind::Cnn1d => sensor_1dcnn(p, in_ch),
        SensorEncoderKind::Imu2clip => imu2clip(p, in_ch),
    }
}

/// Projector (SPEC §6): Linear→BN→GELU→Linear→BN→GELU→Linear, names as a PyTorch
/// `nn.Sequential` (`0`, `1`, `3`, `4`, `6`).
pub fn projector(p: &nn::Path, dim: i64) -> nn::SequentialT {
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

#[cfg(test)]
mod tests {
    use super::*;
    use tch::nn::ModuleT;
    use tch::Device;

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
    fn encoders_map_windows_to_128() {
        tch::manual_seed(1);
        let vs = nn::VarStore::new(Device::Cpu);
        for (i, kind) in [SensorEncoderKind::Cnn1d, SensorEncoderKind::Imu2clip]
            .into_iter()
            .enumerate()
        {
            for c in [25, 2] {
                let enc = sensor_encoder(&(vs.root() / format!("e{i}_{c}")), kind, c);
                let x = Tensor::randn([3, 240, c], (Kind::Float, Device::Cpu));
                assert_eq!(enc.forward_t(&x, true).size(), vec![3, SENSOR_DIM]);
                // Shorter windows are left-padded.
                let short = Tensor::randn([2, 200, c], (Kind::Float, Device::Cpu));
                assert_eq!(enc.forward_t(&short, false).size(), vec![2, SENSOR_DIM]);
            }
        }
        let proj = projector(&(vs.root() / "proj"), 128);
        let x = Tensor::randn([4, 128], (Kind::Float, Device::Cpu));
        assert_eq!(proj.forward_t(&x, true).size(), vec![4, 128]);
    }
}
