//! The single-modal SimCLR baseline of the paper's appendix (`mcrl train --objective simclr`):
//! the locomotion (state) encoder and its projector are pretrained alone, on two augmented
//! views of each state window, with "architectures and hyper-parameters identical to the
//! MCRL4OR" (appendix). The rest of the model (vision, action, fusion) keeps its random
//! initialisation and is never trained, so such a model embeds locomotion only.
//!
//! What the authors' code does (github 1uciusy/CLIP4OR, branch MCRL4OR, `exp.py`; the state-only
//! variant that runs is `pretrain_single_modality_s` in `exp_zoo.py`):
//! - the 25 state channels are normalised per sample and channel, `(x − mean) / max(std, 1)`
//!   with the unbiased std (`exp.py` l.256–257), as for MCRL4OR;
//! - view 1 adds Gaussian noise of mean 0 and *variance* 0.001 (`GaussianNoise(0, .001)`,
//!   l.13–23 and l.79–81: σ = √0.001 ≈ 0.0316 in normalised units); view 2 is the identity
//!   (l.82); nothing else (no scaling, cropping, permutation or masking) touches the states;
//! - each view goes through the state encoder → L2 → state projector → L2 (l.55–60), the
//!   projector being their 3-linear MLP with BatchNorm (`get_proj`), each view's batch on its
//!   own (BatchNorm statistics per view);
//! - the loss is `CrossEntropy(z₁ z₂ᵀ, I)` over the B×B cross-view similarities, one direction
//!   only and without a temperature (l.269–273): [`SimclrLoss::Authors`];
//! - no training loop of theirs calls it with an optimiser step (`main.py` excludes the model,
//!   l.89), so the schedule is the appendix's "identical to MCRL4OR": Adam, batch 64, the
//!   MCRL4OR epochs and learning rates of the chosen architecture.
//!
//! SimCLR itself (Chen et al. 2020), which the paper cites, contrasts the 2B views with each
//! other: NT-Xent, each view's positive the other view of its window, the other 2B − 2 views
//! its negatives, at a temperature; [`SimclrLoss::NtXent`], with the model's learnable
//! temperature (CLIP init 0.07, as MCRL4OR's). It is the default of `--arch paper`; the
//! authors' loss is the default of `--arch reference`. The augmentation is the authors' for
//! both: the paper's IMU2CLIP encoder sees the normalised views too (its input instance norm
//! makes a raw and a normalised window the same input, up to its ε).

use serde::{Deserialize, Serialize};
use tch::nn::VarStore;
use tch::{Kind, Tensor};

use crate::model::sensor::normalise_window;
use crate::model::{Arch, Mcrl};

/// Variance of the authors' state noise (`GaussianNoise(0, .001)`: the second argument is the
/// variance, the noise is `randn · √var`).
pub const AUTHORS_NOISE_VAR: f64 = 1e-3;

/// The contrastive loss between the two views.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SimclrLoss {
    /// SimCLR's NT-Xent over the 2B views, at the model's learnable temperature.
    NtXent,
    /// The authors' `exp.py`: cross-entropy of `z₁ z₂ᵀ` against the diagonal, temperature 1.
    Authors,
}

impl SimclrLoss {
    pub fn name(self) -> &'static str {
        match self {
            Self::NtXent => "nt-xent",
            Self::Authors => "authors",
        }
    }

    /// The default of an architecture: SimCLR's for the paper, the authors' for the reference.
    pub fn for_arch(arch: Arch) -> Self {
        match arch {
            Arch::Paper => Self::NtXent,
            Arch::Reference => Self::Authors,
        }
    }

    /// Whether the loss uses (and trains) the model's `logit_scale`.
    pub fn uses_temperature(self) -> bool {
        self == Self::NtXent
    }
}

impl std::str::FromStr for SimclrLoss {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "nt-xent" => Ok(Self::NtXent),
            "authors" => Ok(Self::Authors),
            o => Err(format!(
                "unknown SimCLR loss `{o}` (expected nt-xent or authors)"
            )),
        }
    }
}

/// The authors' state augmentation: `x + ε`, ε ~ N(0, `var`) element-wise, drawn from the torch
/// generator (deterministic under `tch::manual_seed`).
pub fn gaussian_noise(x: &Tensor, var: f64) -> Tensor {
    if var == 0.0 {
        return x.shallow_clone();
    }
    x + x.randn_like() * var.sqrt()
}

/// The two views of raw state windows (B, T, 25): both normalised per sample and channel,
/// view 1 with Gaussian noise of variance `noise_var`, view 2 as it is.
pub fn views(state: &Tensor, noise_var: f64) -> (Tensor, Tensor) {
    let x = normalise_window(state);
    (gaussian_noise(&x, noise_var), x)
}

/// NT-Xent (SimCLR's normalised temperature-scaled cross-entropy) of two (B, D) batches of
/// L2-normalised embeddings, row i of `z1` and of `z2` being the two views of sample i: the
/// mean over the 2B views of `−log(exp(s_ip/τ) / Σ_{k≠i} exp(s_ik/τ))`, `s` the cosine
/// similarities among all 2B views and p the other view of i; `1/τ = exp(logit_scale)`.
pub fn nt_xent(z1: &Tensor, z2: &Tensor, logit_scale: &Tensor) -> Tensor {
    let b = z1.size()[0];
    let z = Tensor::cat(&[z1, z2], 0);
    let sim = z.matmul(&z.tr()) * logit_scale.exp();
    // A view is not its own negative: its self-similarity leaves the softmax.
    let eye = Tensor::eye(2 * b, (Kind::Bool, z.device()));
    let sim = sim.masked_fill(&eye, f64::NEG_INFINITY);
    let idx = Tensor::arange(2 * b, (Kind::Int64, z.device()));
    let labels = (idx + b).remainder(2 * b);
    sim.cross_entropy_for_logits(&labels)
}

/// The authors' loss: `CrossEntropy(z₁ z₂ᵀ, I)` (view-1 rows against view-2 columns only, no
/// temperature), `exp.py` l.269–273.
pub fn authors_loss(z1: &Tensor, z2: &Tensor) -> Tensor {
    let b = z1.size()[0];
    let labels = Tensor::arange(b, (Kind::Int64, z1.device()));
    z1.matmul(&z2.tr()).cross_entropy_for_logits(&labels)
}

/// The SimCLR loss of a batch of raw state windows (B, T, 25): both views through the state
/// encoder and projector (each view's batch on its own, as the authors run them), then `loss`.
pub fn batch_loss(
    model: &Mcrl,
    state: &Tensor,
    loss: SimclrLoss,
    noise_var: f64,
    train: bool,
) -> Tensor {
    let (v1, v2) = views(state, noise_var);
    let z1 = model.encode_state_input(&v1, train);
    let z2 = model.encode_state_input(&v2, train);
    match loss {
        SimclrLoss::NtXent => nt_xent(&z1, &z2, &model.logit_scale),
        SimclrLoss::Authors => authors_loss(&z1, &z2),
    }
}

/// Whether variable `name` is trained by SimCLR with `loss`.
pub fn is_trained(name: &str, loss: SimclrLoss) -> bool {
    name.starts_with("state_encoder.")
        || name.starts_with("state_projector.")
        || (name == "logit_scale" && loss.uses_temperature())
}

/// Stops gradients to every variable SimCLR does not train (vision, action, fusion, and the
/// temperature under the authors' loss), so that the optimiser holds only the others.
pub fn freeze_untrained(vs: &VarStore, loss: SimclrLoss) {
    for (name, t) in vs.variables() {
        if !is_trained(&name, loss) {
            let _ = t.set_requires_grad(false);
        }
    }
}

/// The temperature a run reports: the model's under NT-Xent, 1 under the authors' loss.
pub fn temperature(model: &Mcrl, loss: SimclrLoss) -> f64 {
    if loss.uses_temperature() {
        model.temperature()
    } else {
        1.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{ModelConfig, VisionPreset, LOGIT_SCALE_INIT};
    use tch::Device;

    fn cpu() -> (Kind, Device) {
        (Kind::Float, Device::Cpu)
    }

    /// A known window (1, 240, 25): channel c is `c · t` over t = 0..239, channel 0 constant 5.
    fn ramp() -> Tensor {
        let t = Tensor::arange(240, cpu()).view([1, 240, 1]);
        let c = Tensor::arange(25, cpu()).view([1, 1, 25]);
        let x = &t * &c;
        let _ = x.narrow(2, 0, 1).fill_(5.0);
        x
    }

    #[test]
    fn views_normalise_the_window_and_view_two_is_the_identity() {
        let x = ramp();
        let (v1, v2) = views(&x, AUTHORS_NOISE_VAR);
        // Channel 0 is constant: mean removed, std clamped to 1 → all zeros.
        assert_eq!(v2.narrow(2, 0, 1).abs().max().double_value(&[]), 0.0);
        // Channel c ≥ 1: (c·t − c·119.5) / (c·std(0..239)), the same normalised ramp for all.
        let std_t = (240.0f64 * 241.0 / 12.0).sqrt(); // unbiased std of 0..239
        for c in [1i64, 7, 24] {
            for t in [0i64, 100, 239] {
                let want = (t as f64 - 119.5) / std_t;
                let got = v2.double_value(&[0, t, c]);
                assert!((got - want).abs() < 1e-5, "c {c} t {t}: {got} vs {want}");
            }
        }
        // View 1 differs from view 2 by noise of mean 0 and variance 0.001.
        let d = (&v1 - &v2).to_kind(Kind::Double);
        let (var, mean) = (d.var(true).double_value(&[]), d.mean(Kind::Double));
        assert!(mean.abs().double_value(&[]) < 2e-3, "noise mean {mean:?}");
        assert!(
            (var / AUTHORS_NOISE_VAR - 1.0).abs() < 0.06,
            "noise var {var}"
        );
        // No noise: both views equal.
        let (a, b) = views(&x, 0.0);
        assert_eq!((a - b).abs().max().double_value(&[]), 0.0);
    }

    #[test]
    fn the_noise_is_deterministic_under_a_seed() {
        let x = Tensor::randn([4, 240, 25], cpu());
        tch::manual_seed(11);
        let a = gaussian_noise(&x, AUTHORS_NOISE_VAR);
        tch::manual_seed(11);
        let b = gaussian_noise(&x, AUTHORS_NOISE_VAR);
        tch::manual_seed(12);
        let c = gaussian_noise(&x, AUTHORS_NOISE_VAR);
        assert_eq!((&a - &b).abs().max().double_value(&[]), 0.0);
        assert!((&a - &c).abs().max().double_value(&[]) > 1e-3);
    }

    /// Plain f64 NT-Xent over rows given as vectors, written from the definition.
    fn nt_xent_by_hand(z1: &[[f64; 2]], z2: &[[f64; 2]], inv_tau: f64) -> f64 {
        let z: Vec<[f64; 2]> = z1.iter().chain(z2).copied().collect();
        let n = z.len();
        let b = z1.len();
        let dot = |a: &[f64; 2], c: &[f64; 2]| a[0] * c[0] + a[1] * c[1];
        let mut total = 0.0;
        for i in 0..n {
            let p = (i + b) % n;
            let denom: f64 = (0..n)
                .filter(|&k| k != i)
                .map(|k| (dot(&z[i], &z[k]) * inv_tau).exp())
                .sum();
            total -= ((dot(&z[i], &z[p]) * inv_tau).exp() / denom).ln();
        }
        total / n as f64
    }

    fn unit(deg: f64) -> [f64; 2] {
        let r = deg.to_radians();
        [r.cos(), r.sin()]
    }

    fn tensor(rows: &[[f64; 2]]) -> Tensor {
        let flat: Vec<f32> = rows.iter().flat_map(|r| r.map(|v| v as f32)).collect();
        Tensor::from_slice(&flat).view([rows.len() as i64, 2])
    }

    #[test]
    fn nt_xent_matches_a_hand_computation_and_pytorch() {
        let z1 = [unit(0.0), unit(90.0), unit(200.0)];
        let z2 = [unit(20.0), unit(80.0), unit(260.0)];
        for scale in [0.0, 1.0, LOGIT_SCALE_INIT] {
            let got = nt_xent(&tensor(&z1), &tensor(&z2), &Tensor::from(scale)).double_value(&[]);
            let want = nt_xent_by_hand(&z1, &z2, f64::exp(scale));
            assert!((got - want).abs() < 1e-5, "scale {scale}: {got} vs {want}");
        }
        // The same inputs through PyTorch 2.11 (float64):
        //   z = torch.cat([z1, z2]); s = z @ z.T / tau; s.fill_diagonal_(-inf)
        //   F.cross_entropy(s, (torch.arange(6) + 3) % 6) = 0.8624041906 (tau 1), 0.4428269670 (tau 0.5)
        for (tau, torch_value) in [(1.0f64, 0.862_404_190_6), (0.5, 0.442_826_967_0)] {
            let got = nt_xent(&tensor(&z1), &tensor(&z2), &Tensor::from((1.0 / tau).ln()))
                .double_value(&[]);
            assert!((got - torch_value).abs() < 1e-5, "tau {tau}: {got}");
        }
        // With B = 1 the only candidate is the positive: the loss is 0.
        let one = nt_xent(
            &tensor(&z1[..1]),
            &tensor(&z2[..1]),
            &Tensor::from(LOGIT_SCALE_INIT),
        );
        assert!(one.double_value(&[]).abs() < 1e-6);
    }

    #[test]
    fn the_authors_loss_is_one_directional_at_temperature_one() {
        let z1 = [unit(0.0), unit(90.0), unit(200.0)];
        let z2 = [unit(20.0), unit(80.0), unit(260.0)];
        let dot = |a: &[f64; 2], c: &[f64; 2]| a[0] * c[0] + a[1] * c[1];
        let mut want = 0.0;
        for i in 0..3 {
            let denom: f64 = z2.iter().map(|k| dot(&z1[i], k).exp()).sum();
            want -= (dot(&z1[i], &z2[i]).exp() / denom).ln();
        }
        want /= 3.0;
        let got = authors_loss(&tensor(&z1), &tensor(&z2)).double_value(&[]);
        assert!((got - want).abs() < 1e-5, "{got} vs {want}");
        // PyTorch 2.11: F.cross_entropy(z1 @ z2.T, torch.eye(3)), as exp.py calls it.
        assert!((got - 0.519_485_712).abs() < 1e-5, "{got}");
        // Not symmetric: swapping the views changes it.
        let swapped = authors_loss(&tensor(&z2), &tensor(&z1)).double_value(&[]);
        assert!((swapped - got).abs() > 1e-3);
    }

    #[test]
    fn only_the_state_encoder_and_projector_are_trained() {
        for (arch, loss) in [
            (Arch::Paper, SimclrLoss::NtXent),
            (Arch::Reference, SimclrLoss::Authors),
        ] {
            tch::manual_seed(1);
            let vs = VarStore::new(Device::Cpu);
            let mut cfg = ModelConfig::new(arch, VisionPreset::SwinNano, false);
            cfg.embed_dim = 16;
            let m = Mcrl::new(&vs.root(), &cfg);
            freeze_untrained(&vs, loss);
            let state = Tensor::randn([4, 240, 25], cpu());
            let l = batch_loss(&m, &state, loss, AUTHORS_NOISE_VAR, true);
            assert!(l.double_value(&[]).is_finite());
            l.backward();
            let vars = vs.variables();
            let trained: Vec<&String> = vars
                .iter()
                .filter(|(_, t)| t.requires_grad())
                .map(|(n, _)| n)
                .collect();
            assert!(trained.iter().all(|n| is_trained(n, loss)), "{trained:?}");
            assert!(trained.iter().any(|n| n.starts_with("state_encoder.")));
            assert_eq!(
                trained.iter().any(|n| *n == "logit_scale"),
                loss == SimclrLoss::NtXent
            );
            for n in &trained {
                assert!(vars[*n].grad().defined(), "{arch:?}: {n} got no gradient");
            }
        }
    }
}
