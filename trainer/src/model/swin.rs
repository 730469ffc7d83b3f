//! Swin Transformer (v1) as in torchvision's `swin_t`: 4×4 patch embedding, shifted-window
//! attention with a relative position bias and the shift mask, patch merging, padding of each
//! stage's feature map to window multiples, stochastic depth. Variable names follow
//! torchvision's state dict (`features.<i>.<j>.attn.qkv.weight`, …) so that ImageNet weights
//! load with a near-identity key mapping (see [`load_torchvision`]).

use std::collections::HashMap;
use std::path::Path as FsPath;
use std::sync::Mutex;

use serde::{Deserialize, Serialize};
use tch::nn::{self, ModuleT};
use tch::{Device, Kind, Tensor};

use crate::error::TrainError;

/// The architecture of a Swin backbone and the image size it is fed.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SwinConfig {
    /// Input height and width in pixels (the stored 448×112 image is resized when they differ).
    pub image_height: i64,
    pub image_width: i64,
    pub patch_size: i64,
    pub embed_dim: i64,
    pub depths: Vec<i64>,
    pub num_heads: Vec<i64>,
    pub window_size: i64,
    pub mlp_ratio: f64,
    pub stochastic_depth_prob: f64,
}

impl SwinConfig {
    /// torchvision `swin_t` on the reference's 3×112×448 input.
    pub fn swin_t() -> Self {
        Self {
            image_height: 112,
            image_width: 448,
            patch_size: 4,
            embed_dim: 96,
            depths: vec![2, 2, 6, 2],
            num_heads: vec![3, 6, 12, 24],
            window_size: 7,
            mlp_ratio: 4.0,
            stochastic_depth_prob: 0.2,
        }
    }

    /// The same architecture, narrow and shallow, for CPU runs of a few minutes.
    pub fn swin_micro() -> Self {
        Self {
            embed_dim: 32,
            depths: vec![1, 1, 2, 1],
            num_heads: vec![1, 2, 4, 8],
            stochastic_depth_prob: 0.1,
            ..Self::swin_t()
        }
    }

    /// A test-sized model on a 112×28 downscaled image.
    pub fn swin_nano() -> Self {
        Self {
            image_height: 28,
            image_width: 112,
            embed_dim: 16,
            depths: vec![1, 1, 1, 1],
            num_heads: vec![1, 2, 2, 4],
            stochastic_depth_prob: 0.0,
            ..Self::swin_t()
        }
    }

    /// Channels of the last stage (768 for Swin-T).
    pub fn out_dim(&self) -> i64 {
        self.embed_dim * (1 << (self.depths.len().saturating_sub(1)))
    }
}

fn linear(p: nn::Path, i: i64, o: i64, bias: bool) -> nn::Linear {
    // torchvision: trunc_normal_(std=0.02) on weights, zeros on biases.
    let cfg = nn::LinearConfig {
        ws_init: nn::Init::Randn {
            mean: 0.,
            stdev: 0.02,
        },
        bs_init: if bias {
            Some(nn::Init::Const(0.))
        } else {
            None
        },
        bias,
    };
    nn::linear(p, i, o, cfg)
}

fn layer_norm(p: nn::Path, dim: i64) -> nn::LayerNorm {
    nn::layer_norm(p, vec![dim], Default::default())
}

/// torchvision's `StochasticDepth(p, "row")`: drops the residual branch per sample.
fn stochastic_depth(xs: Tensor, p: f64, train: bool) -> Tensor {
    if !train || p <= 0.0 {
        return xs;
    }
    let survival = 1.0 - p;
    let mut shape = vec![xs.size()[0]];
    shape.extend(std::iter::repeat_n(1, xs.dim() - 1));
    let noise =
        Tensor::empty(shape.as_slice(), (xs.kind(), xs.device())).bernoulli_float_(survival);
    xs * (noise / survival)
}

/// `relative_position_index` of torchvision (a buffer there, recomputed here): (w⁴,) int64.
pub fn relative_position_index(w: i64, device: Device) -> Tensor {
    let n = (w * w) as usize;
    let mut idx = Vec::with_capacity(n * n);
    for a in 0..n as i64 {
        let (ha, wa) = (a / w, a % w);
        for b in 0..n as i64 {
            let (hb, wb) = (b / w, b % w);
            idx.push((ha - hb + w - 1) * (2 * w - 1) + (wa - wb + w - 1));
        }
    }
    Tensor::from_slice(&idx).to_device(device)
}

/// The shift mask of torchvision's `shifted_window_attention` for a padded map, shape
/// (num_windows, N, N) with 0 inside a region and -100 across regions.
fn shift_mask(pad_h: i64, pad_w: i64, w: i64, shift: (i64, i64)) -> Tensor {
    let region = |pos: i64, size: i64, s: i64| -> i64 {
        // slices (0, -w), (-w, -s), (-s, None)
        if pos < size - w {
            0
        } else if pos < size - s {
            1
        } else {
            2
        }
    };
    let mut label = vec![0i64; (pad_h * pad_w) as usize];
    for h in 0..pad_h {
        for x in 0..pad_w {
            label[(h * pad_w + x) as usize] =
                region(h, pad_h, shift.0) * 3 + region(x, pad_w, shift.1);
        }
    }
    let (nh, nw, n) = (pad_h / w, pad_w / w, (w * w) as usize);
    let mut mask = Vec::with_capacity((nh * nw) as usize * n * n);
    for wh in 0..nh {
        for ww in 0..nw {
            let tok = |t: usize| {
                let (i, j) = (t as i64 / w, t as i64 % w);
                label[((wh * w + i) * pad_w + ww * w + j) as usize]
            };
            for a in 0..n {
                for b in 0..n {
                    mask.push(if tok(a) == tok(b) { 0f32 } else { -100f32 });
                }
            }
        }
    }
    Tensor::from_slice(&mask).view([nh * nw, n as i64, n as i64])
}

/// `ShiftedWindowAttention`: names `qkv`, `proj`, `relative_position_bias_table`.
#[derive(Debug)]
struct WindowAttention {
    qkv: nn::Linear,
    proj: nn::Linear,
    table: Tensor,
    index: Tensor,
    window: i64,
    shift: i64,
    heads: i64,
    masks: Mutex<HashMap<(i64, i64, i64, i64), Tensor>>,
}

impl WindowAttention {
    fn new(p: nn::Path, dim: i64, heads: i64, window: i64, shift: i64) -> Self {
        let table = p.var(
            "relative_position_bias_table",
            &[(2 * window - 1) * (2 * window - 1), heads],
            nn::Init::Randn {
                mean: 0.,
                stdev: 0.02,
            },
        );
        Self {
            qkv: linear(&p / "qkv", dim, 3 * dim, true),
            proj: linear(&p / "proj", dim, dim, true),
            table,
            index: relative_position_index(window, p.device()),
            window,
            shift,
            heads,
            masks: Mutex::new(HashMap::new()),
        }
    }

    fn mask(&self, pad_h: i64, pad_w: i64, sh: i64, sw: i64, device: Device) -> Tensor {
        let key = (pad_h, pad_w, sh, sw);
        let mut cache = match self.masks.lock() {
            Ok(c) => c,
            Err(poisoned) => poisoned.into_inner(),
        };
        cache
            .entry(key)
            .or_insert_with(|| shift_mask(pad_h, pad_w, self.window, (sh, sw)).to_device(device))
            .shallow_clone()
    }

    /// xs: (B, H, W, C) → (B, H, W, C).
    fn forward(&self, xs: &Tensor) -> Tensor {
        let (b, h, w, c) = xs.size4().expect("window attention input is B×H×W×C");
        let ws = self.window;
        let pad_r = (ws - w % ws) % ws;
        let pad_b = (ws - h % ws) % ws;
        let mut x = xs.constant_pad_nd([0, 0, 0, pad_r, 0, pad_b]);
        let (ph, pw) = (h + pad_b, w + pad_r);
        // No shift along an axis that a single window covers.
        let sh = if ws >= ph { 0 } else { self.shift };
        let sw = if ws >= pw { 0 } else { self.shift };
        if sh + sw > 0 {
            x = x.roll([-sh, -sw], [1, 2]);
        }
        let (nh, nw) = (ph / ws, pw / ws);
        let nwin = nh * nw;
        let n = ws * ws;
        let x = x
            .view([b, nh, ws, nw, ws, c])
            .permute([0, 1, 3, 2, 4, 5])
            .reshape([b * nwin, n, c]);
        let hd = c / self.heads;
        let qkv = x
            .apply(&self.qkv)
            .reshape([b * nwin, n, 3, self.heads, hd])
            .permute([2, 0, 3, 1, 4]);
        let (q, k, v) = (qkv.get(0), qkv.get(1), qkv.get(2));
        let q = q * (hd as f64).powf(-0.5);
        let mut attn = q.matmul(&k.transpose(-2, -1));
        let bias = self
            .table
            .index_select(0, &self.index)
            .view([n, n, self.heads])
            .permute([2, 0, 1])
            .unsqueeze(0);
        attn += bias;
        if sh + sw > 0 {
            let mask = self.mask(ph, pw, sh, sw, xs.device());
            attn = (attn.view([b, nwin, self.heads, n, n]) + mask.unsqueeze(1).unsqueeze(0))
                .view([b * nwin, self.heads, n, n]);
        }
        let attn = attn.softmax(-1, attn.kind());
        let x = attn
            .matmul(&v)
            .transpose(1, 2)
            .reshape([b * nwin, n, c])
            .apply(&self.proj);
        let mut x = x
            .view([b, nh, nw, ws, ws, c])
            .permute([0, 1, 3, 2, 4, 5])
            .reshape([b, ph, pw, c]);
        if sh + sw > 0 {
            x = x.roll([sh, sw], [1, 2]);
        }
        x.narrow(1, 0, h).narrow(2, 0, w).contiguous()
    }
}

/// `SwinTransformerBlock`: norm1, attn, norm2, mlp.0 / mlp.3, residuals with stochastic depth.
#[derive(Debug)]
struct SwinBlock {
    norm1: nn::LayerNorm,
    attn: WindowAttention,
    norm2: nn::LayerNorm,
    fc1: nn::Linear,
    fc2: nn::Linear,
    sd_prob: f64,
}

impl ModuleT for SwinBlock {
    fn forward_t(&self, xs: &Tensor, train: bool) -> Tensor {
        let y = self.attn.forward(&xs.apply(&self.norm1));
        let xs = xs + stochastic_depth(y, self.sd_prob, train);
        let y = xs
            .apply(&self.norm2)
            .apply(&self.fc1)
            .gelu("none")
            .apply(&self.fc2);
        &xs + stochastic_depth(y, self.sd_prob, train)
    }
}

fn swin_block(
    p: nn::Path,
    dim: i64,
    heads: i64,
    cfg: &SwinConfig,
    shift: i64,
    sd: f64,
) -> SwinBlock {
    let hidden = (dim as f64 * cfg.mlp_ratio) as i64;
    SwinBlock {
        norm1: layer_norm(&p / "norm1", dim),
        attn: WindowAttention::new(&p / "attn", dim, heads, cfg.window_size, shift),
        norm2: layer_norm(&p / "norm2", dim),
        fc1: linear(&p / "mlp" / "0", dim, hidden, true),
        fc2: linear(&p / "mlp" / "3", hidden, dim, true),
        sd_prob: sd,
    }
}

/// `PatchMerging`: pad to even, concat the 2×2 neighbours, norm, reduction (no bias).
fn patch_merging(p: nn::Path, dim: i64) -> nn::Func<'static> {
    let norm = layer_norm(&p / "norm", 4 * dim);
    let reduction = linear(&p / "reduction", 4 * dim, 2 * dim, false);
    nn::func(move |xs| {
        let (_, h, w, _) = xs.size4().expect("patch merging input is B×H×W×C");
        let x = xs.constant_pad_nd([0, 0, 0, w % 2, 0, h % 2]);
        let x0 = x.slice(1, 0, None, 2).slice(2, 0, None, 2);
        let x1 = x.slice(1, 1, None, 2).slice(2, 0, None, 2);
        let x2 = x.slice(1, 0, None, 2).slice(2, 1, None, 2);
        let x3 = x.slice(1, 1, None, 2).slice(2, 1, None, 2);
        Tensor::cat(&[x0, x1, x2, x3], -1)
            .apply(&norm)
            .apply(&reduction)
    })
}

/// The backbone's four stages, for dense prediction (segmentation's decoder reads every
/// stage): stage 0 is the patch embedding and the first blocks, stage `i > 0` the patch merging
/// and blocks of level `i`. Each maps channel-last maps (B, H, W, C) to (B, H/2, W/2, 2C), but
/// stage 0, which takes the image (B, 3, H, W) and returns (B, H/4, W/4, C). Variables are
/// created in the same order and with the same names as [`swin`]'s, so a seed gives both the
/// same weights and one's variables load into the other.
pub fn swin_stages(p: &nn::Path, cfg: &SwinConfig) -> Vec<nn::SequentialT> {
    let features = p / "features";
    let c0 = cfg.embed_dim;
    let conv = nn::conv2d(
        &features / "0" / "0",
        3,
        c0,
        cfg.patch_size,
        nn::ConvConfig {
            stride: cfg.patch_size,
            ..Default::default()
        },
    );
    let ln = layer_norm(&features / "0" / "2", c0);
    let mut stage = nn::seq_t().add_fn(move |xs| xs.apply(&conv).permute([0, 2, 3, 1]).apply(&ln));
    let mut stages = Vec::with_capacity(cfg.depths.len());
    let total: i64 = cfg.depths.iter().sum();
    let mut block_id = 0i64;
    let mut dim = c0;
    for (level, (&depth, &heads)) in cfg.depths.iter().zip(&cfg.num_heads).enumerate() {
        let sp = &features / (2 * level + 1).to_string();
        for j in 0..depth {
            let sd = cfg.stochastic_depth_prob * block_id as f64 / ((total - 1).max(1)) as f64;
            let shift = if j % 2 == 0 { 0 } else { cfg.window_size / 2 };
            stage = stage.add(swin_block(&sp / j.to_string(), dim, heads, cfg, shift, sd));
            block_id += 1;
        }
        stages.push(stage);
        stage = nn::seq_t();
        if level + 1 < cfg.depths.len() {
            stage = stage.add(patch_merging(&features / (2 * level + 2).to_string(), dim));
            dim *= 2;
        }
    }
    stages
}

/// The Swin backbone up to the pooled feature: input (B, 3, H, W) float, output (B, out_dim).
/// `p` is the module's root (torchvision's `features.*` and `norm.*` live directly under it).
pub fn swin(p: &nn::Path, cfg: &SwinConfig) -> nn::SequentialT {
    let mut seq = nn::seq_t();
    for stage in swin_stages(p, cfg) {
        seq = seq.add(stage);
    }
    let norm = layer_norm(p / "norm", cfg.out_dim());
    seq.add_fn(move |xs| {
        xs.apply(&norm)
            .mean_dim([1i64, 2].as_slice(), false, Kind::Float)
    })
}

/// Loads torchvision `swin_t` ImageNet weights exported as safetensors
/// (`safetensors.torch.save_file(torchvision.models.swin_t(weights="IMAGENET1K_V1").state_dict(), f)`)
/// into the variables under `prefix` of `vs`.
///
/// Key mapping: torchvision key `k` → `<prefix>.k` for every `features.*` and `norm.*` tensor;
/// `features.*.attn.relative_position_index` (a buffer, recomputed here) and `head.*` (the
/// ImageNet classifier, replaced by our projection head) are skipped. Every backbone variable
/// must be present with the same shape, else the load fails and names the first offender.
pub fn load_torchvision(
    vs: &nn::VarStore,
    prefix: &str,
    file: &FsPath,
) -> Result<usize, TrainError> {
    let tensors = Tensor::read_safetensors(file).map_err(|e| TrainError::Pretrained {
        path: file.to_path_buf(),
        reason: e.to_string(),
    })?;
    let theirs: HashMap<String, Tensor> = tensors
        .into_iter()
        .filter(|(k, _)| !k.ends_with("relative_position_index") && !k.starts_with("head."))
        .collect();
    let mut ours = vs.variables();
    let backbone: Vec<String> = ours
        .keys()
        .filter(|k| {
            k.strip_prefix(prefix)
                .and_then(|r| r.strip_prefix('.'))
                .is_some_and(|r| r.starts_with("features.") || r.starts_with("norm."))
        })
        .cloned()
        .collect();
    let _guard = tch::no_grad_guard();
    let mut loaded = 0;
    for name in backbone {
        let key = &name[prefix.len() + 1..];
        let src = theirs.get(key).ok_or_else(|| TrainError::Pretrained {
            path: file.to_path_buf(),
            reason: format!("it has no tensor `{key}`"),
        })?;
        let Some(dst) = ours.get_mut(&name) else {
            continue;
        };
        if src.size() != dst.size() {
            return Err(TrainError::Pretrained {
                path: file.to_path_buf(),
                reason: format!(
                    "`{key}` has shape {:?} where the model expects {:?} (only the swin-t preset matches torchvision's swin_t)",
                    src.size(),
                    dst.size()
                ),
            });
        }
        dst.copy_(&src.to_kind(dst.kind()));
        loaded += 1;
    }
    Ok(loaded)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relative_index_matches_torchvision_formula() {
        let idx = relative_position_index(7, Device::Cpu);
        assert_eq!(idx.size(), vec![49 * 49]);
        // token 0 to itself: (0 + 6) * 13 + (0 + 6) = 84; max index = 168.
        assert_eq!(idx.int64_value(&[0]), 84);
        assert_eq!(idx.max().int64_value(&[]), 168);
        assert_eq!(idx.min().int64_value(&[]), 0);
    }

    #[test]
    fn shift_mask_separates_regions() {
        let m = shift_mask(14, 14, 7, (3, 3));
        assert_eq!(m.size(), vec![4, 49, 49]);
        // The first window lies in one region: no masking.
        assert_eq!(m.get(0).abs().sum(Kind::Float).double_value(&[]), 0.0);
        // The last window mixes four regions.
        assert!(m.get(3).min().double_value(&[]) < -99.0);
    }

    #[test]
    fn swin_shapes_on_the_stored_aspect_ratio() {
        tch::manual_seed(0);
        let vs = nn::VarStore::new(Device::Cpu);
        let cfg = SwinConfig::swin_nano();
        let net = swin(&vs.root(), &cfg);
        let x = Tensor::rand(
            [2, 3, cfg.image_height, cfg.image_width],
            (Kind::Float, Device::Cpu),
        );
        let y = net.forward_t(&x, true);
        assert_eq!(y.size(), vec![2, cfg.out_dim()]);
        assert_eq!(y.isfinite().all().int64_value(&[]), 1);
        let names: Vec<String> = vs.variables().into_keys().collect();
        for want in [
            "features.0.0.weight",
            "features.0.2.bias",
            "features.1.0.attn.qkv.weight",
            "features.1.0.attn.relative_position_bias_table",
            "features.1.0.mlp.3.weight",
            "features.2.reduction.weight",
            "features.2.norm.weight",
            "features.7.0.norm2.weight",
            "norm.weight",
        ] {
            assert!(names.iter().any(|n| n == want), "missing {want}");
        }
    }

    #[test]
    fn swin_stages_are_swins_variables_and_feature_maps() {
        let cfg = SwinConfig::swin_nano();
        tch::manual_seed(3);
        let whole = nn::VarStore::new(Device::Cpu);
        let _w = swin(&whole.root(), &cfg);
        tch::manual_seed(3);
        let split = nn::VarStore::new(Device::Cpu);
        let stages = swin_stages(&split.root(), &cfg);
        let (a, b) = (whole.variables(), split.variables());
        // The same weights under the same names, but the final norm, which pooling needs.
        assert_eq!(a.len(), b.len() + 2);
        for (k, v) in &b {
            assert_eq!((v - &a[k]).abs().max().double_value(&[]), 0.0, "{k}");
        }
        let mut x = Tensor::rand([1, 3, 32, 64], (Kind::Float, Device::Cpu));
        let mut shapes = Vec::new();
        for s in &stages {
            x = s.forward_t(&x, false);
            shapes.push(x.size());
        }
        assert_eq!(
            shapes,
            [
                vec![1, 8, 16, 16],
                vec![1, 4, 8, 32],
                vec![1, 2, 4, 64],
                vec![1, 1, 2, 128]
            ]
        );
    }

    #[test]
    fn swin_t_variable_shapes_match_torchvision() {
        let vs = nn::VarStore::new(Device::Cpu);
        let cfg = SwinConfig::swin_t();
        let _net = swin(&vs.root(), &cfg);
        let v = vs.variables();
        let shape = |k: &str| v.get(k).map(|t| t.size()).unwrap_or_default();
        assert_eq!(shape("features.0.0.weight"), vec![96, 3, 4, 4]);
        assert_eq!(
            shape("features.1.1.attn.relative_position_bias_table"),
            vec![169, 3]
        );
        assert_eq!(shape("features.5.5.attn.qkv.weight"), vec![1152, 384]);
        assert_eq!(shape("features.6.reduction.weight"), vec![768, 1536]);
        assert_eq!(shape("norm.weight"), vec![768]);
        // 28.29M parameters in torchvision's swin_t, of which 769k are the ImageNet head.
        let n: i64 = v.values().map(|t| t.numel() as i64).sum();
        assert_eq!(n, 28_288_354 - 769_000);
    }

    #[test]
    fn torchvision_weights_load_by_name_and_shape() {
        let dir = tempfile::tempdir().expect("tempdir");
        let cfg = SwinConfig::swin_nano();
        tch::manual_seed(10);
        let src = nn::VarStore::new(Device::Cpu);
        let _a = swin(&src.root(), &cfg);
        // A torchvision-style file: bare names, plus a buffer and a classifier head to skip.
        let mut named: Vec<(String, Tensor)> = src.variables().into_iter().collect();
        named.push((
            "features.1.0.attn.relative_position_index".into(),
            relative_position_index(7, Device::Cpu),
        ));
        named.push((
            "head.weight".into(),
            Tensor::zeros([1000, 128], (Kind::Float, Device::Cpu)),
        ));
        let file = dir.path().join("swin.safetensors");
        Tensor::write_safetensors(&named, &file).expect("write");

        tch::manual_seed(11);
        let dst = nn::VarStore::new(Device::Cpu);
        let _b = swin(&(dst.root() / "vision"), &cfg);
        let n = load_torchvision(&dst, "vision", &file).expect("load");
        assert_eq!(n, src.variables().len());
        let theirs = src.variables();
        for (k, v) in dst.variables() {
            let d = (&v - &theirs[&k["vision.".len()..]])
                .abs()
                .max()
                .double_value(&[]);
            assert_eq!(d, 0.0, "{k}");
        }
        // A bigger model does not fit: the error names the tensor.
        let wide = nn::VarStore::new(Device::Cpu);
        let _c = swin(&(wide.root() / "vision"), &SwinConfig::swin_micro());
        let e = load_torchvision(&wide, "vision", &file).expect_err("mismatch");
        assert!(matches!(e, TrainError::Pretrained { .. }), "{e}");
        assert!(e.to_string().contains("features."), "{e}");
    }
}
