//! The MCRL4OR model in its two architectures (SPEC §6, trainer/README.md has the table):
//!
//! - [`Arch::Paper`] (default): the paper's text. Swin (`vision.*`, torchvision names) with a
//!   2-layer MLP head (`vision.head.{0,2}`), IMU2CLIP encoders for state and action
//!   (`state_encoder.net.*`, `action_encoder.net.*`), 2-layer MLP projectors on the three
//!   encoders (`{vision,action,state}_projector.{0,2}`), a 2-layer MLP fusion of the projected
//!   vision and action (`fusion.{0,2}`), L2 normalisation of the two aligned embeddings, ImageNet
//!   mean/std on pixels.
//! - [`Arch::Reference`]: the authors' `CLIP4OR` module with their names (`vision_encoder.0.*`
//!   = torchvision swin_t, `vision_encoder.1` = Linear(768, 128), `vision_projector`,
//!   `action_encoder`, `action_projector`, `action_vision_cmb` = Linear(256, 128),
//!   `state_encoder`, `state_projector`): every encoder and projector output L2-normalised,
//!   the sensor windows normalised per sample and channel, pixels in [0, 1].
//!
//! Both: a learnable temperature `logit_scale` (CLIP init, no clamp) and the symmetric InfoNCE.
//! "mask a" zeroes the projected action embedding (the authors' `use_action=False`).
//!
//! [`Objective`] says what the model was pretrained for: MCRL4OR's cross-modal alignment, or
//! the appendix's single-modal SimCLR baseline (`crate::simclr`), which trains the state
//! encoder and projector alone (the other parts keep their random initialisation).

pub mod export;
pub mod sensor;
pub mod swin;

use serde::{Deserialize, Serialize};
use tch::nn::{self, ModuleT};
use tch::{Kind, Tensor};

use mcrl_schemas::channels::{EMBED_DIM, IMAGE_HEIGHT, IMAGE_WIDTH, N_ACTION, N_STATE};

pub use swin::SwinConfig;

/// Which network is trained.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Arch {
    /// The paper's text with IMU2CLIP's encoder (the default).
    #[default]
    Paper,
    /// The authors' published `CLIP4OR` module and preprocessing.
    Reference,
}

impl Arch {
    pub fn name(self) -> &'static str {
        match self {
            Self::Paper => "paper",
            Self::Reference => "reference",
        }
    }

    /// Where the Swin backbone's variables live (torchvision's `features.*`, `norm.*` below it).
    pub fn backbone_prefix(self) -> &'static str {
        match self {
            Self::Paper => "vision",
            Self::Reference => "vision_encoder.0",
        }
    }
}

impl std::str::FromStr for Arch {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "paper" => Ok(Self::Paper),
            "reference" => Ok(Self::Reference),
            o => Err(format!(
                "unknown architecture `{o}` (expected paper or reference)"
            )),
        }
    }
}

/// What a model is pretrained for (`mcrl train --objective`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Objective {
    /// Locomotion ↔ (observation + action) alignment, symmetric InfoNCE (the paper).
    #[default]
    Mcrl4or,
    /// The appendix's single-modal baseline: two augmented views of each state window,
    /// contrasted with each other; only the state encoder and projector are trained.
    Simclr,
}

impl Objective {
    pub fn name(self) -> &'static str {
        match self {
            Self::Mcrl4or => "mcrl4or",
            Self::Simclr => "simclr",
        }
    }
}

impl std::str::FromStr for Objective {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "mcrl4or" => Ok(Self::Mcrl4or),
            "simclr" => Ok(Self::Simclr),
            o => Err(format!(
                "unknown objective `{o}` (expected mcrl4or or simclr)"
            )),
        }
    }
}

/// Named sizes of the Swin backbone.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum VisionPreset {
    /// The paper's Swin-T (28M parameters) on 112×448.
    SwinT,
    /// Same architecture, dim 32, depths 1-1-2-1, heads 1-2-4-8, on 112×448.
    SwinMicro,
    /// Tests: dim 16, depths 1-1-1-1, on a 28×112 downscale.
    SwinNano,
}

impl VisionPreset {
    pub fn config(self) -> SwinConfig {
        match self {
            Self::SwinT => SwinConfig::swin_t(),
            Self::SwinMicro => SwinConfig::swin_micro(),
            Self::SwinNano => SwinConfig::swin_nano(),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::SwinT => "swin-t",
            Self::SwinMicro => "swin-micro",
            Self::SwinNano => "swin-nano",
        }
    }
}

impl std::str::FromStr for VisionPreset {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "swin-t" => Ok(Self::SwinT),
            "swin-micro" => Ok(Self::SwinMicro),
            "swin-nano" => Ok(Self::SwinNano),
            o => Err(format!(
                "unknown vision preset `{o}` (expected swin-t, swin-micro or swin-nano)"
            )),
        }
    }
}

/// Everything needed to rebuild a model; stored in `models/<id>/config.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    pub arch: Arch,
    pub vision_preset: VisionPreset,
    pub vision: SwinConfig,
    /// Width of the embeddings and of the sensor encoders (128; smaller only in tests).
    pub embed_dim: i64,
    /// The "mask a" baseline: the action embedding is zeroed in training and in queries.
    pub mask_action: bool,
    /// Normalise pixels with ImageNet mean/std (paper; the reference feeds [0, 1] pixels).
    pub imagenet_norm: bool,
    /// What the model was pretrained for (configs written before it existed: MCRL4OR).
    #[serde(default)]
    pub objective: Objective,
}

impl ModelConfig {
    pub fn new(arch: Arch, preset: VisionPreset, mask_action: bool) -> Self {
        Self {
            arch,
            vision_preset: preset,
            vision: preset.config(),
            embed_dim: EMBED_DIM as i64,
            mask_action,
            imagenet_norm: arch == Arch::Paper,
            objective: Objective::Mcrl4or,
        }
    }

    /// Whether the loader must resize the stored 448×112 JPEG.
    pub fn needs_resize(&self) -> bool {
        self.vision.image_width != IMAGE_WIDTH as i64
            || self.vision.image_height != IMAGE_HEIGHT as i64
    }
}

/// `ln(1/0.07)`, CLIP's temperature initialisation.
pub const LOGIT_SCALE_INIT: f64 = 2.659_260_036_932_778_4;

/// The encoders and heads. Inputs: images as u8 (B, H, W, 3) at the model's size, raw states
/// (B, T, 25) and actions (B, T, 2), T ≤ 240, all on the model's device.
#[derive(Debug)]
pub struct Mcrl {
    pub config: ModelConfig,
    vision: nn::SequentialT,
    vision_projector: nn::SequentialT,
    state_encoder: Box<dyn ModuleT>,
    state_projector: nn::SequentialT,
    action_encoder: Box<dyn ModuleT>,
    action_projector: nn::SequentialT,
    fusion: nn::SequentialT,
    pub logit_scale: Tensor,
    pixel_mean: Tensor,
    pixel_std: Tensor,
}

/// The three embeddings of a batch, each (B, d) and L2-normalised.
#[derive(Debug)]
pub struct Embeddings {
    pub locomotion: Tensor,
    pub scene: Tensor,
    /// The vision encoder's feature (before the projector).
    pub vision: Tensor,
}

/// What the three encoders give for a batch, before the projectors, fusion and normalisation
/// ([`Mcrl::heads`]): data-parallel training with synchronised BatchNorm gathers these across
/// ranks, since the reference architecture's BatchNorms are all in the projectors.
#[derive(Debug)]
pub struct Features {
    /// The vision network's output (Swin and its head or linear layer), (B, d).
    pub vision: Tensor,
    pub state: Tensor,
    pub action: Tensor,
}

impl Features {
    /// Each feature passed through `f` (e.g. a gather across ranks).
    pub fn try_map<E>(&self, mut f: impl FnMut(&Tensor) -> Result<Tensor, E>) -> Result<Self, E> {
        Ok(Self {
            vision: f(&self.vision)?,
            state: f(&self.state)?,
            action: f(&self.action)?,
        })
    }
}

/// Variable-name prefixes of the parts after the encoders: the projectors, the fusion and the
/// temperature (both architectures' names).
pub const HEAD_PREFIXES: [&str; 6] = [
    "vision_projector",
    "state_projector",
    "action_projector",
    "fusion",
    "action_vision_cmb",
    "logit_scale",
];

fn l2(x: &Tensor) -> Tensor {
    let n = x.norm_scalaropt_dim(2.0, [-1], true).clamp_min(1e-12);
    x / n
}

impl Mcrl {
    pub fn new(p: &nn::Path, config: &ModelConfig) -> Self {
        let d = config.embed_dim;
        let c = config.vision.out_dim();
        let ns = N_STATE as i64;
        let na = N_ACTION as i64;
        let (
            vision,
            vision_projector,
            state_encoder,
            state_projector,
            action_encoder,
            action_projector,
            fusion,
        ): (_, _, Box<dyn ModuleT>, _, Box<dyn ModuleT>, _, _) = match config.arch {
            Arch::Paper => {
                let vp = p / "vision";
                let vision = nn::seq_t()
                    .add(swin::swin(&vp, &config.vision))
                    .add(sensor::mlp2(&(&vp / "head"), c, c, d));
                (
                    vision,
                    sensor::mlp2(&(p / "vision_projector"), d, d, d),
                    Box::new(sensor::Imu2clip::new(&(p / "state_encoder"), ns, d)),
                    sensor::mlp2(&(p / "state_projector"), d, d, d),
                    Box::new(sensor::Imu2clip::new(&(p / "action_encoder"), na, d)),
                    sensor::mlp2(&(p / "action_projector"), d, d, d),
                    sensor::mlp2(&(p / "fusion"), 2 * d, 2 * d, d),
                )
            }
            Arch::Reference => {
                let vp = p / "vision_encoder";
                let vision = nn::seq_t()
                    .add(swin::swin(&(&vp / "0"), &config.vision))
                    .add(nn::linear(&vp / "1", c, d, Default::default()));
                (
                    vision,
                    sensor::ref_projector(&(p / "vision_projector"), d),
                    Box::new(sensor::RefSensorCnn::new(&(p / "state_encoder"), ns, d)),
                    sensor::ref_projector(&(p / "state_projector"), d),
                    Box::new(sensor::RefSensorCnn::new(&(p / "action_encoder"), na, d)),
                    sensor::ref_projector(&(p / "action_projector"), d),
                    nn::seq_t().add(nn::linear(
                        p / "action_vision_cmb",
                        2 * d,
                        d,
                        Default::default(),
                    )),
                )
            }
        };
        let dev = p.device();
        Self {
            config: config.clone(),
            vision,
            vision_projector,
            state_encoder,
            state_projector,
            action_encoder,
            action_projector,
            fusion,
            logit_scale: p.var("logit_scale", &[], nn::Init::Const(LOGIT_SCALE_INIT)),
            pixel_mean: Tensor::from_slice(&[0.485f32, 0.456, 0.406])
                .view([1, 3, 1, 1])
                .to_device(dev),
            pixel_std: Tensor::from_slice(&[0.229f32, 0.224, 0.225])
                .view([1, 3, 1, 1])
                .to_device(dev),
        }
    }

    fn reference(&self) -> bool {
        self.config.arch == Arch::Reference
    }

    /// The reference L2-normalises every encoder and projector output; the paper only the
    /// two aligned embeddings.
    fn between(&self, x: Tensor) -> Tensor {
        if self.reference() {
            l2(&x)
        } else {
            x
        }
    }

    /// Sensor windows as the encoders take them: the reference normalises each sample and
    /// channel (`(x − mean) / max(std, 1)`); the paper's encoder normalises inside.
    fn sensor_input(&self, x: &Tensor) -> Tensor {
        if self.reference() {
            sensor::normalise_window(x)
        } else {
            x.shallow_clone()
        }
    }

    /// u8 (B, H, W, 3) → float (B, 3, H, W) in [0, 1], ImageNet-normalised when configured.
    pub fn preprocess(&self, images: &Tensor) -> Tensor {
        let x = images.permute([0, 3, 1, 2]).to_kind(Kind::Float) / 255.0;
        if self.config.imagenet_norm {
            (x - &self.pixel_mean) / &self.pixel_std
        } else {
            x
        }
    }

    /// Locomotion embedding of raw states (B, T, 25).
    pub fn encode_state(&self, state: &Tensor, train: bool) -> Tensor {
        self.encode_state_input(&self.sensor_input(state), train)
    }

    /// Raw states (B, T, 25) as the state encoder takes them: normalised per sample and
    /// channel for the reference, unchanged for the paper (its encoder normalises inside).
    pub fn state_input(&self, state: &Tensor) -> Tensor {
        self.sensor_input(state)
    }

    /// Locomotion embedding of states already prepared by [`Mcrl::state_input`] (or
    /// augmented after it, as SimCLR does).
    pub fn encode_state_input(&self, input: &Tensor, train: bool) -> Tensor {
        let f = self.between(self.state_encoder.forward_t(input, train));
        l2(&self.state_projector.forward_t(&f, train))
    }

    /// Scene (fused) and vision embeddings of images (B, H, W, 3) u8 and raw actions (B, T, 2).
    pub fn encode_scene(&self, images: &Tensor, action: &Tensor, train: bool) -> (Tensor, Tensor) {
        let vf = self.vision.forward_t(&self.preprocess(images), train);
        let vision = l2(&vf);
        let vf = if self.reference() {
            vision.shallow_clone()
        } else {
            vf
        };
        let v = self.between(self.vision_projector.forward_t(&vf, train));
        let a = self.between(
            self.action_encoder
                .forward_t(&self.sensor_input(action), train),
        );
        let a = self.between(self.action_projector.forward_t(&a, train));
        let a = if self.config.mask_action {
            a.zeros_like()
        } else {
            a
        };
        let scene = l2(&self.fusion.forward_t(&Tensor::cat(&[&v, &a], 1), train));
        (scene, vision)
    }

    pub fn forward(
        &self,
        images: &Tensor,
        state: &Tensor,
        action: &Tensor,
        train: bool,
    ) -> Embeddings {
        self.heads(&self.features(images, state, action, train), train)
    }

    /// The encoders' outputs (see [`Features`]).
    pub fn features(
        &self,
        images: &Tensor,
        state: &Tensor,
        action: &Tensor,
        train: bool,
    ) -> Features {
        let state = self.between(
            self.state_encoder
                .forward_t(&self.sensor_input(state), train),
        );
        let vision = self.vision.forward_t(&self.preprocess(images), train);
        let action = self.between(
            self.action_encoder
                .forward_t(&self.sensor_input(action), train),
        );
        Features {
            vision,
            state,
            action,
        }
    }

    /// Projectors, fusion and normalisation on the encoders' outputs: what
    /// [`Mcrl::encode_state`] and [`Mcrl::encode_scene`] compute after their encoders.
    pub fn heads(&self, f: &Features, train: bool) -> Embeddings {
        let locomotion = l2(&self.state_projector.forward_t(&f.state, train));
        let vision = l2(&f.vision);
        let vf = if self.reference() {
            vision.shallow_clone()
        } else {
            f.vision.shallow_clone()
        };
        let v = self.between(self.vision_projector.forward_t(&vf, train));
        let a = self.between(self.action_projector.forward_t(&f.action, train));
        let a = if self.config.mask_action {
            a.zeros_like()
        } else {
            a
        };
        let scene = l2(&self.fusion.forward_t(&Tensor::cat(&[&v, &a], 1), train));
        Embeddings {
            locomotion,
            scene,
            vision,
        }
    }

    /// Current temperature `1 / exp(logit_scale)`.
    pub fn temperature(&self) -> f64 {
        (-self.logit_scale.double_value(&[])).exp()
    }

    /// Symmetric InfoNCE: mean of the cross-entropies of locomotion→scene and scene→locomotion
    /// logits `exp(logit_scale) · L Sᵀ` against the diagonal.
    pub fn loss(&self, e: &Embeddings) -> Tensor {
        info_nce(&e.locomotion, &e.scene, &self.logit_scale)
    }
}

/// The symmetric InfoNCE of two (B, D) normalised embedding batches.
pub fn info_nce(a: &Tensor, b: &Tensor, logit_scale: &Tensor) -> Tensor {
    let logits = a.matmul(&b.tr()) * logit_scale.exp();
    let n = a.size()[0];
    let labels = Tensor::arange(n, (Kind::Int64, a.device()));
    let l1 = logits.cross_entropy_for_logits(&labels);
    let l2 = logits.tr().cross_entropy_for_logits(&labels);
    (l1 + l2) / 2.0
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    #[test]
    fn model_shapes_and_normalisation() {
        for arch in [Arch::Paper, Arch::Reference] {
            tch::manual_seed(3);
            let vs = nn::VarStore::new(Device::Cpu);
            let cfg = ModelConfig::new(arch, VisionPreset::SwinNano, false);
            let m = Mcrl::new(&vs.root(), &cfg);
            let b = 4;
            let img = Tensor::randint(255, [b, 28, 112, 3], (Kind::Uint8, Device::Cpu));
            let s = Tensor::randn([b, 240, 25], (Kind::Float, Device::Cpu));
            let a = Tensor::randn([b, 240, 2], (Kind::Float, Device::Cpu));
            let e = m.forward(&img, &s, &a, true);
            for t in [&e.locomotion, &e.scene, &e.vision] {
                assert_eq!(t.size(), vec![b, 128]);
                let norms = t.norm_scalaropt_dim(2.0, [1], false);
                assert!((norms - 1.0).abs().max().double_value(&[]) < 1e-5);
            }
            let loss = m.loss(&e).double_value(&[]);
            assert!(loss.is_finite() && loss > 0.0);
            assert!((m.temperature() - 0.07).abs() < 1e-6);
            let names: Vec<String> = vs.variables().into_keys().collect();
            let want = match arch {
                Arch::Paper => [
                    "vision.head.2.weight",
                    "fusion.2.bias",
                    "state_encoder.net.5.weight_hh_l0",
                ],
                Arch::Reference => [
                    "vision_encoder.1.weight",
                    "action_vision_cmb.bias",
                    "state_encoder.gn4.weight",
                ],
            };
            for w in want {
                assert!(names.iter().any(|n| n == w), "{arch:?} lacks {w}");
            }
        }
    }

    #[test]
    fn info_nce_of_perfect_alignment_is_small() {
        let x = Tensor::eye(8, (Kind::Float, Device::Cpu));
        let scale = Tensor::from(LOGIT_SCALE_INIT);
        let good = info_nce(&x, &x, &scale).double_value(&[]);
        let bad = info_nce(&x, &x.roll([1], [0]), &scale).double_value(&[]);
        assert!(good < 0.01, "{good}");
        assert!(bad > 10.0, "{bad}");
        // Hand value: uniform logits give ln(B).
        let zeros = Tensor::zeros([8, 8], (Kind::Float, Device::Cpu));
        let flat = info_nce(&zeros, &zeros, &scale).double_value(&[]);
        assert!((flat - 8f64.ln()).abs() < 1e-6);
    }

    #[test]
    fn mask_action_ignores_the_action() {
        for arch in [Arch::Paper, Arch::Reference] {
            tch::manual_seed(4);
            let vs = nn::VarStore::new(Device::Cpu);
            let cfg = ModelConfig::new(arch, VisionPreset::SwinNano, true);
            let m = Mcrl::new(&vs.root(), &cfg);
            let img = Tensor::randint(255, [2, 28, 112, 3], (Kind::Uint8, Device::Cpu));
            let a1 = Tensor::randn([2, 240, 2], (Kind::Float, Device::Cpu));
            let a2 = Tensor::randn([2, 240, 2], (Kind::Float, Device::Cpu));
            let (s1, _) = m.encode_scene(&img, &a1, false);
            let (s2, _) = m.encode_scene(&img, &a2, false);
            assert_eq!((s1 - s2).abs().max().double_value(&[]), 0.0);
        }
    }
}
