//! OFF-Net's encoder-decoder on the trainer's Swin backbone (`mcrl_trainer::swin_stages`), as
//! the authors ran it for Table 3 (OFF-Net's `MixVisionTransformer` with `only_extra_v_encoder`):
//! the four Swin stages give features at 1/4, 1/8, 1/16 and 1/32 of the input; the decoder
//! (OFF-Net's `Head`, SegFormer's all-MLP head) maps each to `decoder_dim` channels, upsamples
//! them to 1/4, concatenates, fuses them with a 1×1 convolution + BatchNorm + ReLU, and a 1×1
//! convolution gives the two classes' logits at 1/4 of the input.
//!
//! With surface normals (`use_normal`), both inputs go through the first stage (shared weights,
//! as OFF-Net shares its first stage), are fused by OFF-Net's cross-attention gate
//! `a = σ(fc(x + y))`, `x ← a·x + x`, `y ← (1 − a)·y + y`, and the sum feeds the later stages.
//!
//! The authors map each Swin stage through a Linear before the head's own Linear; two Linears
//! in a row are one, so here the head's Linear reads the stage directly.
//!
//! Variables: `backbone.features.*` (torchvision's `swin_t` names, so a trained mcrl model's
//! vision encoder or ImageNet weights load by name), `cam.fc.*`, `head.*`.

use serde::{Deserialize, Serialize};
use tch::nn::{self, ModuleT};
use tch::{Kind, Tensor};

use mcrl_trainer::VisionPreset;
use mcrl_trainer::{swin_stages, SwinConfig};

/// Where the backbone's variables live.
pub const BACKBONE: &str = "backbone";

/// Everything needed to rebuild a segmentation network (stored as its `config.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SegNetConfig {
    pub backbone_preset: VisionPreset,
    pub backbone: SwinConfig,
    /// Network input in pixels (multiples of 32; the paper: 640×352).
    pub input_width: i64,
    pub input_height: i64,
    /// Width of the decoder (OFF-Net: 256).
    pub decoder_dim: i64,
    /// RGB + surface normal (true) or RGB only.
    pub use_normal: bool,
}

/// The network.
#[derive(Debug)]
pub struct SegNet {
    stages: Vec<nn::SequentialT>,
    cam: nn::Linear,
    embed: Vec<nn::Linear>,
    fuse: nn::Conv2D,
    fuse_bn: nn::BatchNorm,
    pred: nn::Conv2D,
    pixel_mean: Tensor,
    pixel_std: Tensor,
    use_normal: bool,
}

fn linear(p: nn::Path, i: i64, o: i64) -> nn::Linear {
    let cfg = nn::LinearConfig {
        ws_init: nn::Init::Randn {
            mean: 0.,
            stdev: 0.02,
        },
        bs_init: Some(nn::Init::Const(0.)),
        bias: true,
    };
    nn::linear(p, i, o, cfg)
}

impl SegNet {
    pub fn new(p: &nn::Path, cfg: &SegNetConfig) -> Self {
        let stages = swin_stages(&(p / BACKBONE), &cfg.backbone);
        let c0 = cfg.backbone.embed_dim;
        let d = cfg.decoder_dim;
        let head = p / "head";
        let embed = (0..stages.len())
            .map(|i| {
                let c = c0 << i;
                linear(&head / format!("linear_c{}", i + 1) / "proj", c, d)
            })
            .collect::<Vec<_>>();
        let conv = |p: nn::Path, i: i64, o: i64, bias: bool| {
            nn::conv2d(
                p,
                i,
                o,
                1,
                nn::ConvConfig {
                    bias,
                    ..Default::default()
                },
            )
        };
        let n = embed.len() as i64;
        let dev = p.device();
        Self {
            stages,
            cam: linear(p / "cam" / "fc", c0, c0),
            fuse: conv(&head / "linear_fuse" / "conv", n * d, d, false),
            fuse_bn: nn::batch_norm2d(&head / "linear_fuse" / "bn", d, Default::default()),
            pred: conv(&head / "linear_pred", d, 2, true),
            embed,
            pixel_mean: Tensor::from_slice(&[0.485f32, 0.456, 0.406])
                .view([1, 3, 1, 1])
                .to_device(dev),
            pixel_std: Tensor::from_slice(&[0.229f32, 0.224, 0.225])
                .view([1, 3, 1, 1])
                .to_device(dev),
            use_normal: cfg.use_normal,
        }
    }

    /// Logits (B, 2, H/4, W/4) of RGB (B, 3, H, W) in [0, 1] and, when the network uses them,
    /// surface normals (B, 3, H, W). Class 1 is traversable.
    pub fn forward_t(&self, rgb: &Tensor, normal: Option<&Tensor>, train: bool) -> Tensor {
        let x = (rgb - &self.pixel_mean) / &self.pixel_std;
        let mut c = self.stages[0].forward_t(&x, train);
        let mut next = c.shallow_clone();
        if let (true, Some(n)) = (self.use_normal, normal) {
            let y = self.stages[0].forward_t(n, train);
            let a = (&c + &y).apply(&self.cam).sigmoid();
            let x = &a * &c + &c;
            let y = (1.0 - &a) * &y + &y;
            next = &x + &y;
            c = x;
        }
        let mut features = vec![c];
        for stage in &self.stages[1..] {
            next = stage.forward_t(&next, train);
            features.push(next.shallow_clone());
        }
        let size = features[0].size();
        let (h, w) = (size[1], size[2]);
        let decoded: Vec<Tensor> = features
            .iter()
            .zip(&self.embed)
            .rev()
            .map(|(f, lin)| {
                f.apply(lin)
                    .permute([0, 3, 1, 2])
                    .upsample_bilinear2d([h, w], false, None, None)
            })
            .collect();
        Tensor::cat(&decoded, 1)
            .apply(&self.fuse)
            .apply_t(&self.fuse_bn, train)
            .relu()
            .dropout(0.1, train)
            .apply(&self.pred)
    }
}

/// Per-pixel "traversable" of logits (B, 2, h, w) upsampled to (height, width): (B, height·width).
pub fn predict_masks(logits: &Tensor, height: i64, width: i64) -> Tensor {
    logits
        .upsample_bilinear2d([height, width], false, None, None)
        .argmax(1, false)
        .eq(1)
        .to_kind(Kind::Bool)
        .flatten(1, 2)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    pub fn nano(use_normal: bool) -> SegNetConfig {
        SegNetConfig {
            backbone_preset: VisionPreset::SwinNano,
            backbone: SwinConfig::swin_nano(),
            input_width: 64,
            input_height: 32,
            decoder_dim: 8,
            use_normal,
        }
    }

    #[test]
    fn logits_at_a_quarter_of_the_input_with_and_without_normals() {
        for use_normal in [false, true] {
            tch::manual_seed(0);
            let vs = nn::VarStore::new(Device::Cpu);
            let net = SegNet::new(&vs.root(), &nano(use_normal));
            let rgb = Tensor::rand([2, 3, 32, 64], (Kind::Float, Device::Cpu));
            let normal = Tensor::rand([2, 3, 32, 64], (Kind::Float, Device::Cpu));
            let y = net.forward_t(&rgb, Some(&normal), true);
            assert_eq!(y.size(), vec![2, 2, 8, 16]);
            assert_eq!(y.isfinite().all().int64_value(&[]), 1);
            let names: Vec<String> = vs.variables().into_keys().collect();
            assert!(names.iter().any(|n| n == "backbone.features.0.0.weight"));
            assert!(names.iter().any(|n| n == "head.linear_c4.proj.weight"));
            let masks = predict_masks(&y, 32, 64);
            assert_eq!(masks.size(), vec![2, 32 * 64]);
            // The normals change the output only when the network uses them.
            let other = net.forward_t(&rgb, Some(&(normal * 0.0)), false);
            let again = net.forward_t(&rgb, None, false);
            let differs = (other - again).abs().max().double_value(&[]) > 0.0;
            assert_eq!(differs, use_normal);
        }
    }
}
