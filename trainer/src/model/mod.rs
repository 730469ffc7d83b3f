//! The MCRL4OR model (paper §3.3, SPEC §6): a Swin vision encoder with a 2-layer MLP head, state
//! and action sequence encoders, the fusion of vision and action, projectors, 128-d L2-normalised
//! embeddings, a learnable temperature and the symmetric InfoNCE loss.
//!
//! Variable layout (also the names of the exported safetensors):
//! `vision.features.*`, `vision.norm.*` (torchvision `swin_t` names), `vision.head.{0,2}`,
//! `state_encoder.*`, `action_encoder.*`, `fusion.*`, `state_projector.*`,
//! `scene_projector.*`, `logit_scale`.

pub mod sensor;
pub mod swin;

use serde::{Deserialize, Serialize};
use tch::nn::{self, ModuleT};
use tch::{Kind, Tensor};

use mcrl_schemas::channels::{EMBED_DIM, IMAGE_HEIGHT, IMAGE_WIDTH, N_ACTION, N_STATE};

pub use sensor::SensorEncoderKind;
pub use swin::SwinConfig;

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

/// How vision and action embeddings are fused into the scene embedding.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FusionKind {
    /// Paper: 2-layer MLP on concat(vision, action).
    Mlp,
    /// Reference code: Linear(256, 128).
    Linear,
}

impl std::str::FromStr for FusionKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "mlp" => Ok(Self::Mlp),
            "linear" => Ok(Self::Linear),
            o => Err(format!("unknown fusion `{o}` (expected mlp or linear)")),
        }
    }
}

/// Everything needed to rebuild a model; stored in `models/<id>/config.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    pub vision_preset: VisionPreset,
    pub vision: SwinConfig,
    pub sensor_encoder: SensorEncoderKind,
    pub fusion: FusionKind,
    pub embed_dim: i64,
    /// The "mask a" baseline: the action input is zeroed in training and in queries.
    pub mask_action: bool,
    /// Normalise images with ImageNet mean/std (the pretrained weights expect it; the
    /// reference code feeds [0, 1] pixels).
    pub imagenet_norm: bool,
}

impl ModelConfig {
    pub fn new(
        preset: VisionPreset,
        sensor: SensorEncoderKind,
        fusion: FusionKind,
        mask_action: bool,
    ) -> Self {
        Self {
            vision_preset: preset,
            vision: preset.config(),
            sensor_encoder: sensor,
            fusion,
            embed_dim: EMBED_DIM as i64,
            mask_action,
            imagenet_norm: true,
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

/// The three encoders and heads. Inputs: images as u8 (B, H, W, 3) at the model's size, states
/// (B, 240, 25), actions (B, 240, 2), all on the model's device.
#[derive(Debug)]
pub struct Mcrl {
    pub config: ModelConfig,
    vision: nn::SequentialT,
    state_encoder: nn::SequentialT,
    action_encoder: nn::SequentialT,
    fusion: nn::SequentialT,
    state_projector: nn::SequentialT,
    scene_projector: nn::SequentialT,
    pub logit_scale: Tensor,
    pixel_mean: Tensor,
    pixel_std: Tensor,
}

/// The three embeddings of a batch, each (B, 128) and L2-normalised.
#[derive(Debug)]
pub struct Embeddings {
    pub locomotion: Tensor,
    pub scene: Tensor,
    pub vision: Tensor,
}

fn l2(x: &Tensor) -> Tensor {
    let n = x.norm_scalaropt_dim(2.0, [-1], true).clamp_min(1e-12);
    x / n
}

impl Mcrl {
    pub fn new(p: &nn::Path, config: &ModelConfig) -> Self {
        let d = config.embed_dim;
        let vp = p / "vision";
        let backbone = swin::swin(&vp, &config.vision);
        let c = config.vision.out_dim();
        let h0 = nn::linear(&vp / "head" / "0", c, c, Default::default());
        let h2 = nn::linear(&vp / "head" / "2", c, d, Default::default());
        let vision = nn::seq_t()
            .add(backbone)
            .add(h0)
            .add_fn(|x| x.gelu("none"))
            .add(h2);
        let fp = p / "fusion";
        let fusion = match config.fusion {
            FusionKind::Mlp => nn::seq_t()
                .add(nn::linear(&fp / "0", 2 * d, 2 * d, Default::default()))
                .add_fn(|x| x.gelu("none"))
                .add(nn::linear(&fp / "2", 2 * d, d, Default::default())),
            FusionKind::Linear => {
                nn::seq_t().add(nn::linear(&fp / "0", 2 * d, d, Default::default()))
            }
        };
        let dev = p.device();
        Self {
            config: config.clone(),
            vision,
            state_encoder: sensor::sensor_encoder(
                &(p / "state_encoder"),
                config.sensor_encoder,
                N_STATE as i64,
            ),
            action_encoder: sensor::sensor_encoder(
                &(p / "action_encoder"),
                config.sensor_encoder,
                N_ACTION as i64,
            ),
            fusion,
            state_projector: sensor::projector(&(p / "state_projector"), d),
            scene_projector: sensor::projector(&(p / "scene_projector"), d),
            logit_scale: p.var("logit_scale", &[], nn::Init::Const(LOGIT_SCALE_INIT)),
            pixel_mean: Tensor::from_slice(&[0.485f32, 0.456, 0.406])
                .view([1, 3, 1, 1])
                .to_device(dev),
            pixel_std: Tensor::from_slice(&[0.229f32, 0.224, 0.225])
                .view([1, 3, 1, 1])
                .to_device(dev),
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

    /// Locomotion embedding of states (B, 240, 25).
    pub fn encode_state(&self, state: &Tensor, train: bool) -> Tensor {
        let h = l2(&self.state_encoder.forward_t(state, train));
        l2(&self.state_projector.forward_t(&h, train))
    }

    /// Scene (fused) and vision embeddings of images (B, H, W, 3) u8 and actions (B, 240, 2).
    pub fn encode_scene(&self, images: &Tensor, action: &Tensor, train: bool) -> (Tensor, Tensor) {
        let v = l2(&self.vision.forward_t(&self.preprocess(images), train));
        let action = if self.config.mask_action {
            action.zeros_like()
        } else {
            action.shallow_clone()
        };
        let a = l2(&self.action_encoder.forward_t(&action, train));
        let fused = self.fusion.forward_t(&Tensor::cat(&[&v, &a], 1), train);
        (l2(&self.scene_projector.forward_t(&fused, train)), v)
    }

    pub fn forward(
        &self,
        images: &Tensor,
        state: &Tensor,
        action: &Tensor,
        train: bool,
    ) -> Embeddings {
        let locomotion = self.encode_state(state, train);
        let (scene, vision) = self.encode_scene(images, action, train);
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
        for (sensor, fusion) in [
            (SensorEncoderKind::Cnn1d, FusionKind::Linear),
            (SensorEncoderKind::Imu2clip, FusionKind::Mlp),
        ] {
            tch::manual_seed(3);
            let vs = nn::VarStore::new(Device::Cpu);
            let cfg = ModelConfig::new(VisionPreset::SwinNano, sensor, fusion, false);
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
        tch::manual_seed(4);
        let vs = nn::VarStore::new(Device::Cpu);
        let cfg = ModelConfig::new(
            VisionPreset::SwinNano,
            SensorEncoderKind::Cnn1d,
            FusionKind::Mlp,
            true,
        );
        let m = Mcrl::new(&vs.root(), &cfg);
        let img = Tensor::randint(255, [2, 28, 112, 3], (Kind::Uint8, Device::Cpu));
        let a1 = Tensor::randn([2, 240, 2], (Kind::Float, Device::Cpu));
        let a2 = Tensor::randn([2, 240, 2], (Kind::Float, Device::Cpu));
        let (s1, _) = m.encode_scene(&img, &a1, false);
        let (s2, _) = m.encode_scene(&img, &a2, false);
        assert_eq!((s1 - s2).abs().max().double_value(&[]), 0.0);
    }
}
