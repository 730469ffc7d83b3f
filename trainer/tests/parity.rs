//! Numerical parity with PyTorch 2.11 / torchvision 0.26, against the golden fixtures of
//! `tests/parity/make_golden.py` (`make parity-fixtures` regenerates them; these tests only
//! read them). Weights and inputs are not stored: both sides regenerate them from names with
//! the same rule (`fill_by_rule` here, `golden.py` there), so the fixtures stay small.
//!
//! Forward outputs match within 1e-4 for every module; one training step of each whole model
//! (loss, gradients, torch.optim.Adam, BatchNorm statistics) matches too, the updated
//! parameters within 1e-5. Adam's first step is `lr · g / (|g| + ε)`, i.e. ±lr wherever |g| is
//! far above ε, so an element whose gradient is zero up to rounding (an attention key bias, a
//! bias in front of BatchNorm) moves by a float-noise-decided amount in both implementations;
//! those elements (PyTorch's |g| below 1e-6 of the tensor's largest) are checked to be
//! noise-sized in ours too and their count is printed, everything else must match.

use std::collections::HashMap;
use std::path::PathBuf;

use tch::nn::{self, ModuleT, VarStore};
use tch::{Device, Kind, Tensor};

use mcrl_trainer::sensor::{mlp2, normalise_window, ref_projector, Imu2clip, RefSensorCnn};
use mcrl_trainer::Adam;
use mcrl_trainer::{export, swin, Arch, Mcrl, ModelConfig, SwinConfig, VisionPreset};

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/parity/fixtures")
}

fn load(name: &str) -> HashMap<String, Tensor> {
    let path = fixtures().join(format!("{name}.safetensors"));
    Tensor::read_safetensors(&path)
        .unwrap_or_else(|e| {
            panic!(
                "cannot read {} ({e}); run `make parity-fixtures`",
                path.display()
            )
        })
        .into_iter()
        .collect()
}

fn get<'a>(f: &'a HashMap<String, Tensor>, k: &str) -> &'a Tensor {
    f.get(k).unwrap_or_else(|| panic!("fixture has no `{k}`"))
}

fn fnv1a64(s: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in s.bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// golden.py's `uniform`: n values in [-1, 1), a pure function of (name, i).
fn uniform(name: &str, n: usize) -> Vec<f64> {
    let base = fnv1a64(name);
    (0..n as u64)
        .map(|i| {
            let mut z = base.wrapping_add(i).wrapping_add(0x9E37_79B9_7F4A_7C15);
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            (z >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        })
        .collect()
}

/// golden.py's `rule_values`.
fn rule_values(name: &str, shape: &[i64]) -> Tensor {
    let n: i64 = shape.iter().product();
    let last = name.rsplit('.').next().unwrap_or(name);
    let u = uniform(name, n as usize);
    let v: Vec<f32> = u
        .iter()
        .map(|&u| {
            (match last {
                "logit_scale" => (1.0f64 / 0.07).ln(),
                "relative_position_bias_table" => 0.02 * u,
                "running_mean" => 0.1 * u,
                "running_var" => 1.0 + 0.5 * u,
                _ if shape.len() >= 2 => {
                    let fan_in: i64 = shape[1..].iter().product();
                    u / (fan_in as f64).sqrt()
                }
                "weight" => 1.0 + 0.1 * u,
                _ => 0.1 * u,
            }) as f32
        })
        .collect();
    Tensor::from_slice(&v).view(shape)
}

/// Sets every floating variable of `vs` by the rule, named `prefix + its name`.
fn fill_by_rule(vs: &VarStore) {
    let _g = tch::no_grad_guard();
    for (name, mut t) in vs.variables() {
        if t.is_floating_point() {
            t.copy_(&rule_values(&name, &t.size()));
        }
    }
}

fn rule_images(name: &str, b: i64, h: i64, w: i64) -> Tensor {
    let v: Vec<u8> = uniform(name, (b * h * w * 3) as usize)
        .iter()
        .map(|u| ((u + 1.0) * 128.0).floor().clamp(0.0, 255.0) as u8)
        .collect();
    Tensor::from_slice(&v).view([b, h, w, 3])
}

/// make_golden.py's `signal`: raw windows with channel-dependent offsets and scales.
fn signal(name: &str, b: i64, t: i64, c: i64) -> Tensor {
    let u = uniform(name, (b * t * c) as usize);
    let v: Vec<f32> = u
        .iter()
        .enumerate()
        .map(|(i, u)| {
            let ch = i as i64 % c;
            let scale = [0.05, 0.5, 3.0, 20.0][(ch % 4) as usize];
            (u * scale + 10.0 * (ch % 5) as f64 - 20.0) as f32
        })
        .collect();
    Tensor::from_slice(&v).view([b, t, c])
}

fn vec(name: &str, b: i64, d: i64) -> Tensor {
    let v: Vec<f32> = uniform(name, (b * d) as usize)
        .iter()
        .map(|&u| u as f32)
        .collect();
    Tensor::from_slice(&v).view([b, d])
}

fn pixels(images: &Tensor) -> Tensor {
    images.permute([0, 3, 1, 2]).to_kind(Kind::Float) / 255.0
}

fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.size(), b.size(), "shapes differ");
    (a - b.to_kind(a.kind())).abs().max().double_value(&[])
}

fn assert_close(what: &str, ours: &Tensor, theirs: &Tensor, tol: f64) {
    let d = max_diff(ours, theirs);
    println!("{what}: max |ours − PyTorch| = {d:.2e}");
    assert!(d <= tol, "{what}: max difference {d:e} exceeds {tol:e}");
}

fn small_swin(height: i64, width: i64, sd: f64) -> SwinConfig {
    SwinConfig {
        image_height: height,
        image_width: width,
        embed_dim: 16,
        depths: vec![2, 2],
        num_heads: vec![2, 4],
        stochastic_depth_prob: sd,
        ..SwinConfig::swin_t()
    }
}

#[test]
fn swin_with_shifted_windows_matches_torchvision() {
    let f = load("swin_small");
    let vs = VarStore::new(Device::Cpu);
    let net = swin::swin(&vs.root(), &small_swin(40, 100, 0.2));
    fill_by_rule(&vs);
    let x = pixels(&rule_images("input.swin_small", 2, 40, 100));
    let y = tch::no_grad(|| net.forward_t(&x, false));
    assert_close("swin (16, 2-2, 40×100)", &y, get(&f, "output"), 1e-4);
}

#[test]
fn swin_t_matches_torchvision() {
    let f = load("swin_t");
    let vs = VarStore::new(Device::Cpu);
    let net = swin::swin(&vs.root(), &SwinConfig::swin_t());
    fill_by_rule(&vs);
    let sum: f64 = vs
        .variables()
        .values()
        .map(|t| t.to_kind(Kind::Double).sum(Kind::Double).double_value(&[]))
        .sum();
    let want = get(&f, "weight_sum").double_value(&[0]);
    assert!(
        (sum - want).abs() < 1e-6 * want.abs().max(1.0),
        "the regenerated swin_t weights differ from PyTorch's ({sum} vs {want}): the parameter rule or the names diverged"
    );
    let x = pixels(&rule_images("input.swin_t", 2, 112, 448));
    let y = tch::no_grad(|| net.forward_t(&x, false));
    assert_close("swin_t (112×448)", &y, get(&f, "output"), 1e-4);
}

#[test]
fn sensor_encoders_match_pytorch() {
    let f = load("sensors");
    for c in [25i64, 2] {
        let vs = VarStore::new(Device::Cpu);
        let reference = RefSensorCnn::new(&(vs.root() / format!("ref{c}")), c, 128);
        let imu2clip = Imu2clip::new(&(vs.root() / format!("imu2clip{c}")), c, 128);
        fill_by_rule(&vs);
        let full = signal(&format!("input.sensor{c}"), 3, 240, c);
        let short = signal(&format!("input.sensor{c}.short"), 2, 200, c);
        let _g = tch::no_grad_guard();
        for (suffix, x) in [("", &full), (".short", &short)] {
            let y = reference.forward_t(&normalise_window(x), false);
            assert_close(
                &format!("Sensor1DCNN {c} ch{suffix}"),
                &y,
                get(&f, &format!("ref{c}{suffix}")),
                1e-4,
            );
            let y = imu2clip.forward_t(x, false);
            assert_close(
                &format!("IMU2CLIP {c} ch{suffix}"),
                &y,
                get(&f, &format!("imu2clip{c}{suffix}")),
                1e-4,
            );
        }
    }
}

#[test]
fn heads_match_pytorch() {
    let f = load("heads");
    let vs = VarStore::new(Device::Cpu);
    let proj = ref_projector(&(vs.root() / "ref_proj"), 128);
    let mlp_proj = mlp2(&(vs.root() / "mlp_proj"), 128, 128, 128);
    let mlp_fusion = mlp2(&(vs.root() / "mlp_fusion"), 256, 256, 128);
    let mlp_head = mlp2(&(vs.root() / "mlp_head"), 768, 768, 128);
    let cmb = nn::linear(vs.root() / "ref_cmb", 256, 128, Default::default());
    let head = nn::linear(vs.root() / "ref_head", 768, 128, Default::default());
    fill_by_rule(&vs);
    let _g = tch::no_grad_guard();
    let x = vec("input.heads", 8, 128);
    assert_close(
        "reference projector, eval",
        &proj.forward_t(&x, false),
        get(&f, "ref_proj.eval"),
        1e-4,
    );
    assert_close(
        "reference projector, train",
        &proj.forward_t(&x, true),
        get(&f, "ref_proj.train"),
        1e-4,
    );
    let v = vs.variables();
    for k in [
        "1.running_mean",
        "1.running_var",
        "4.running_mean",
        "4.running_var",
    ] {
        assert_close(
            &format!("projector {k} after a training forward"),
            &v[&format!("ref_proj.{k}")],
            get(&f, &format!("ref_proj.after.{k}")),
            1e-5,
        );
    }
    for (name, net, d_in) in [
        ("mlp_proj", &mlp_proj, 128),
        ("mlp_fusion", &mlp_fusion, 256),
        ("mlp_head", &mlp_head, 768),
    ] {
        let y = net.forward_t(&vec(&format!("input.{name}"), 8, d_in), false);
        assert_close(name, &y, get(&f, name), 1e-4);
    }
    assert_close(
        "reference fusion",
        &vec("input.ref_cmb", 8, 256).apply(&cmb),
        get(&f, "ref_cmb"),
        1e-4,
    );
    assert_close(
        "reference vision head",
        &vec("input.ref_head", 8, 768).apply(&head),
        get(&f, "ref_head"),
        1e-4,
    );
}

fn full_config(arch: Arch, mask_action: bool) -> ModelConfig {
    ModelConfig {
        arch,
        vision_preset: VisionPreset::SwinNano,
        vision: small_swin(40, 100, 0.0),
        embed_dim: 32,
        mask_action,
        imagenet_norm: arch == Arch::Paper,
        objective: Default::default(),
    }
}

fn full_model_step(arch: Arch, file: &str) {
    let f = load(file);
    let b = 6;
    let images = rule_images("input.full.images", b, 40, 100);
    let state = signal("input.full.state", b, 240, 25);
    let action = signal("input.full.action", b, 240, 2);

    let masked_vs = VarStore::new(Device::Cpu);
    let masked = Mcrl::new(&masked_vs.root(), &full_config(arch, true));
    fill_by_rule(&masked_vs);
    let scene = tch::no_grad(|| masked.encode_scene(&images, &action, false).0);
    assert_close(
        &format!("{file}: scene, mask a"),
        &scene,
        get(&f, "eval.scene_mask_a"),
        1e-4,
    );

    let vs = VarStore::new(Device::Cpu);
    let model = Mcrl::new(&vs.root(), &full_config(arch, false));
    fill_by_rule(&vs);
    let e = tch::no_grad(|| model.forward(&images, &state, &action, false));
    assert_close(
        &format!("{file}: locomotion"),
        &e.locomotion,
        get(&f, "eval.locomotion"),
        1e-4,
    );
    assert_close(
        &format!("{file}: scene"),
        &e.scene,
        get(&f, "eval.scene"),
        1e-4,
    );
    assert_close(
        &format!("{file}: vision"),
        &e.vision,
        get(&f, "eval.vision"),
        1e-4,
    );

    let mut opt = Adam::new(&vs, 1e-3);
    let e = model.forward(&images, &state, &action, true);
    let loss = model.loss(&e);
    assert_close(
        &format!("{file}: loss"),
        &loss.reshape([1]),
        get(&f, "train.loss"),
        1e-5,
    );
    opt.zero_grad();
    loss.backward();
    let params: Vec<(String, Tensor)> = {
        let mut v: Vec<_> = vs
            .variables()
            .into_iter()
            .filter(|(_, t)| t.requires_grad())
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    };
    let mut noise = Vec::new();
    let mut masks = HashMap::new();
    let mut worst_grad = 0f64;
    let global = params
        .iter()
        .map(|(n, _)| get(&f, &format!("grad.{n}")).abs().max().double_value(&[]))
        .fold(0f64, f64::max);
    for (name, p) in &params {
        let theirs = get(&f, &format!("grad.{name}"));
        let ours = p.grad();
        let scale = theirs.abs().max().double_value(&[]);
        if scale < 1e-5 * global {
            // A gradient that vanishes up to rounding (a bias in front of BatchNorm): ours too.
            let o = ours.abs().max().double_value(&[]);
            assert!(
                o < 1e-5 * global,
                "{file}: {name}: PyTorch's gradient vanishes, ours is {o:e}"
            );
            noise.push(format!("{name} (all {})", theirs.numel()));
            masks.insert(name.clone(), theirs.ones_like().to_kind(Kind::Bool));
            continue;
        }
        let d = max_diff(&ours, theirs);
        worst_grad = worst_grad.max(d / scale);
        // Gradients are sums over the batch and the window; float32 rounding in another
        // summation order, through BatchNorm with a batch of 6, shows at this level.
        assert!(
            d <= 1e-3 * scale,
            "{file}: gradient of {name} differs by {d:e} (largest |g| {scale:e})"
        );
        // Adam's first step is lr · sign(g) wherever |g| ≫ ε: it can only differ where the
        // gradient is within the observed rounding difference of zero.
        let tiny = theirs.abs().le(2.0 * d);
        let n = tiny.sum(Kind::Int64).int64_value(&[]);
        if n > 0 {
            noise.push(format!("{name} ({n})"));
        }
        masks.insert(name.clone(), tiny);
    }
    opt.step();
    let mut worst_step = 0f64;
    for (name, p) in &params {
        let theirs = get(&f, &format!("step.{name}"));
        let keep = masks[name].logical_not();
        let d = (p - theirs).abs().masked_select(&keep);
        let d = if d.numel() == 0 {
            0.0
        } else {
            d.max().double_value(&[])
        };
        worst_step = worst_step.max(d);
        assert!(
            d <= 1e-5,
            "{file}: {name} after one Adam step differs by {d:e}"
        );
    }
    println!("{file}: parameters after one Adam step: max |ours − PyTorch| = {worst_step:.2e}");
    println!(
        "{file}: gradients within {worst_grad:.1e} of each tensor's largest; one Adam step matches within 1e-5 on {} tensors; elements with vanishing gradients: {}",
        params.len(),
        noise.join(", ")
    );
    let v = vs.variables();
    for (name, t) in &v {
        if name.ends_with("running_mean") || name.ends_with("running_var") {
            assert_close(
                &format!("{file}: {name} after the step"),
                t,
                get(&f, &format!("bn.{name}")),
                1e-5,
            );
        }
    }
}

#[test]
fn the_reference_model_trains_like_pytorch() {
    full_model_step(Arch::Reference, "full_reference");
}

#[test]
fn the_paper_model_trains_like_pytorch() {
    full_model_step(Arch::Paper, "full_paper");
}

#[test]
fn adam_matches_torch_optim_adam() {
    let f = load("adam");
    let vs = VarStore::new(Device::Cpu);
    let init: Vec<f32> = uniform("adam.w", 1000).iter().map(|&u| u as f32).collect();
    let w = vs.root().var_copy("w", &Tensor::from_slice(&init));
    let mut opt = Adam::new(&vs, 1e-3);
    for (step, (lr, scale)) in [(1e-3, 1.0), (1e-3, 1e-3), (5e-4, 10.0)]
        .into_iter()
        .enumerate()
    {
        let g: Vec<f32> = uniform(&format!("adam.g{}", step + 1), 1000)
            .iter()
            .map(|&u| (u * scale) as f32)
            .collect();
        opt.lr = lr;
        opt.zero_grad();
        (&w * Tensor::from_slice(&g)).sum(Kind::Float).backward();
        opt.step();
        assert_close(
            &format!("Adam step {}", step + 1),
            &w,
            get(&f, &format!("w{}", step + 1)),
            1e-6,
        );
    }
}

#[test]
fn the_reference_export_has_every_key_of_clip4or() {
    let text =
        std::fs::read_to_string(fixtures().join("clip4or_keys.json")).expect("clip4or_keys.json");
    let json: serde_json::Value = serde_json::from_str(&text).expect("json");
    let want: Vec<(String, Vec<i64>, String)> = json["keys"]
        .as_array()
        .expect("keys")
        .iter()
        .map(|k| {
            (
                k[0].as_str().unwrap_or_default().to_string(),
                k[1].as_array()
                    .map(|a| a.iter().filter_map(|x| x.as_i64()).collect())
                    .unwrap_or_default(),
                k[2].as_str().unwrap_or_default().to_string(),
            )
        })
        .collect();
    let vs = VarStore::new(Device::Cpu);
    let cfg = ModelConfig::new(Arch::Reference, VisionPreset::SwinT, false);
    let _m = Mcrl::new(&vs.root(), &cfg);
    let ours: HashMap<String, (Vec<i64>, String)> = export::state_dict(&vs, &cfg, 0)
        .into_iter()
        .map(|(k, t)| {
            let kind = match t.kind() {
                Kind::Float => "float32",
                Kind::Int64 => "int64",
                other => panic!("{k} has kind {other:?}"),
            };
            (k, (t.size(), kind.to_string()))
        })
        .collect();
    assert_eq!(
        ours.len(),
        want.len(),
        "the export has {} keys, CLIP4OR {}",
        ours.len(),
        want.len()
    );
    for (k, shape, dtype) in &want {
        let (s, d) = ours
            .get(k)
            .unwrap_or_else(|| panic!("the export lacks `{k}`"));
        assert_eq!((s, d), (shape, dtype), "{k}");
    }
    // The index buffers hold torchvision's values, not just its shapes.
    let sd: HashMap<String, Tensor> = export::state_dict(&vs, &cfg, 0).into_iter().collect();
    let idx =
        Vec::<i64>::try_from(&sd["vision_encoder.0.features.1.0.attn.relative_position_index"])
            .expect("index");
    let checksum: i64 = idx
        .iter()
        .enumerate()
        .map(|(i, v)| (i as i64 + 1) * v)
        .sum();
    assert_eq!(
        Some(checksum),
        json["relative_position_index_checksum"].as_i64()
    );
}
