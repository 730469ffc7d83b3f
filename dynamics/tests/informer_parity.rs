//! Parity of `mcrl_dynamics::informer` with the PyTorch reference `tests/parity/models.py`
//! (`Informer`, written from the MCRL4OR authors' Informer2020), on the fixtures that
//! `tests/parity/make_golden.py informer` writes (PyTorch 2.11, CPU):
//!
//! - the PyTorch state dict loads strictly into ours: every name, shape and dtype (buffers
//!   included: the positional tables, BatchNorm's running statistics and `num_batches_tracked`),
//!   none missing, none extra;
//! - with `attn='prob'` (the sampled key indices of each ProbAttention taken from the fixture)
//!   and with `attn='full'`: the eval-mode output, then in training mode (BatchNorm batch
//!   statistics) the output, the scalar loss `mean(y²) + mean(y)`, the gradients of the three
//!   inputs and of every parameter (the unused ones, which PyTorch leaves without a gradient,
//!   have none in ours either), and the BatchNorm buffers after that forward, all within 1e-5;
//! - the authors' configuration (`exp.py`: d_model 128, 9 heads, ...) has the state dict
//!   names, shapes and dtypes of theirs (`informer_keys.json`).

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;

use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use mcrl_dynamics::{Activation, AttnKind, Informer, InformerConfig, KeySampler};

const TOL: f64 = 1e-5;

fn fixtures() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../tests/parity/fixtures")
}

fn load() -> HashMap<String, Tensor> {
    let path = fixtures().join("informer.safetensors");
    Tensor::read_safetensors(&path)
        .unwrap_or_else(|e| {
            panic!(
                "cannot read {} ({e}); run `make_golden.py informer`",
                path.display()
            )
        })
        .into_iter()
        .collect()
}

fn get<'a>(f: &'a HashMap<String, Tensor>, k: &str) -> &'a Tensor {
    f.get(k)
        .unwrap_or_else(|| panic!("the fixture has no `{k}`"))
}

/// make_golden.py's INFORMER_SMALL.
fn small(attn: AttnKind) -> InformerConfig {
    InformerConfig {
        enc_in: 3,
        dec_in: 2,
        c_out: 7,
        seq_len: 16,
        label_len: 2,
        pred_len: 6,
        factor: 1,
        d_model: 8,
        n_heads: 3,
        e_layers: 2,
        d_layers: 1,
        d_ff: 8,
        dropout: 0.0,
        attn,
        activation: Activation::Gelu,
        distil: true,
        mix: true,
        max_len: 16,
        temporal_size: 4,
    }
}

fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.size(), b.size(), "shapes differ");
    (a.to_kind(Kind::Double) - b.to_kind(Kind::Double))
        .abs()
        .max()
        .double_value(&[])
}

/// Per group: (largest |ours − PyTorch|, largest |PyTorch|).
type Worst = BTreeMap<&'static str, (f64, f64)>;

/// Checks one comparison and records it under `group`.
fn close(worst: &mut Worst, group: &'static str, what: &str, ours: &Tensor, theirs: &Tensor) {
    let d = max_diff(ours, theirs);
    assert!(
        d <= TOL,
        "{what}: max |ours − PyTorch| = {d:e} exceeds {TOL:e}"
    );
    let scale = theirs.to_kind(Kind::Double).abs().max().double_value(&[]);
    let e = worst.entry(group).or_default();
    *e = (e.0.max(d), e.1.max(scale));
}

/// Builds ours and loads the fixture's state dict, strictly.
fn build(f: &HashMap<String, Tensor>, attn: AttnKind) -> (VarStore, Informer) {
    let vs = VarStore::new(Device::Cpu);
    let sampler = match attn {
        AttnKind::Prob => KeySampler::fixed(
            f.iter()
                .filter_map(|(k, v)| {
                    k.strip_prefix("samples.")
                        .map(|n| (n.to_string(), v.shallow_clone()))
                })
                .collect(),
        ),
        AttnKind::Full => KeySampler::seeded(0),
    };
    let net = Informer::new(&vs.root(), &small(attn), sampler).expect("the config is valid");
    let theirs: BTreeMap<&str, &Tensor> = f
        .iter()
        .filter_map(|(k, v)| k.strip_prefix("state.").map(|n| (n, v)))
        .collect();
    let ours = vs.variables();
    let missing: Vec<_> = theirs.keys().filter(|k| !ours.contains_key(**k)).collect();
    let extra: Vec<_> = ours
        .keys()
        .filter(|k| !theirs.contains_key(k.as_str()))
        .collect();
    assert!(
        missing.is_empty() && extra.is_empty(),
        "state dicts differ: ours lacks {missing:?}, has extra {extra:?}"
    );
    tch::no_grad(|| {
        for (k, t) in &theirs {
            let mut o = ours[*k].shallow_clone();
            assert_eq!(o.size(), t.size(), "{k}: shape");
            assert_eq!(o.kind(), t.kind(), "{k}: dtype");
            o.copy_(t);
        }
    });
    (vs, net)
}

fn run(attn: AttnKind, tag: &str) {
    let f = load();
    let (vs, net) = build(&f, attn);
    let mut worst = Worst::new();
    let x_enc = get(&f, "input.x_enc");
    let x_dec = get(&f, "input.x_dec");
    let sensor = get(&f, "input.sensor");

    let y = tch::no_grad(|| net.forward_t(x_enc, x_dec, Some(sensor), None, false))
        .expect("the inputs fit");
    close(
        &mut worst,
        "outputs and loss",
        "eval output",
        &y,
        get(&f, &format!("{tag}.eval.output")),
    );

    let inputs: Vec<Tensor> = [x_enc, x_dec, sensor]
        .iter()
        .map(|t| t.copy().set_requires_grad(true))
        .collect();
    let y = net
        .forward_t(&inputs[0], &inputs[1], Some(&inputs[2]), None, true)
        .expect("the inputs fit");
    let loss = y.square().mean(Kind::Float) + y.mean(Kind::Float);
    loss.backward();
    close(
        &mut worst,
        "outputs and loss",
        "train output",
        &y,
        get(&f, &format!("{tag}.train.output")),
    );
    close(
        &mut worst,
        "outputs and loss",
        "loss",
        &loss.reshape([1]),
        get(&f, &format!("{tag}.loss")),
    );
    for (name, t) in ["x_enc", "x_dec", "sensor"].iter().zip(&inputs) {
        let want = get(&f, &format!("{tag}.grad.input.{name}"));
        close(
            &mut worst,
            "input gradients",
            &format!("d loss / d {name}"),
            &t.grad(),
            want,
        );
    }
    let (mut with_grad, mut without) = (0, Vec::new());
    for (name, t) in vs.variables() {
        if !t.requires_grad() {
            continue;
        }
        match f.get(&format!("{tag}.grad.state.{name}")) {
            Some(want) => {
                close(
                    &mut worst,
                    "parameter gradients",
                    &format!("d loss / d {name}"),
                    &t.grad(),
                    want,
                );
                with_grad += 1;
            }
            None => {
                assert!(
                    !t.grad().defined(),
                    "{name}: PyTorch gives it no gradient, ours has one"
                );
                without.push(name);
            }
        }
    }
    let theirs_with_grad = f
        .keys()
        .filter(|k| k.starts_with(&format!("{tag}.grad.state.")))
        .count();
    assert_eq!(with_grad, theirs_with_grad, "gradients compared");
    without.sort();
    let vars = vs.variables();
    let mut buffers = 0;
    for (k, want) in &f {
        if let Some(n) = k.strip_prefix(&format!("{tag}.after_train.")) {
            let ours = &vars[n];
            assert_eq!(ours.kind(), want.kind(), "{n}: dtype");
            close(&mut worst, "BatchNorm buffers", n, ours, want);
            buffers += 1;
        }
    }
    assert!(buffers >= 5, "BatchNorm buffers compared: {buffers}");
    println!(
        "attn={tag}: {} state entries loaded strictly; {with_grad} parameter gradients, {buffers} BatchNorm entries compared (no gradient in either: {without:?})",
        vars.len()
    );
    for (group, (d, scale)) in &worst {
        println!("  {group}: max |ours − PyTorch| = {d:.2e} (max |PyTorch| {scale:.2e})");
    }
}

#[test]
fn probsparse_informer_matches_pytorch() {
    run(AttnKind::Prob, "prob");
    // Not vacuous: with factor 1 ProbSparse keeps 3 of 16 (then 8) queries, so it differs
    // from full attention on the same weights.
    let f = load();
    let d = max_diff(get(&f, "prob.eval.output"), get(&f, "full.eval.output"));
    assert!(d > 1e-3, "ProbSparse and full attention agree ({d:e})");
}

#[test]
fn full_attention_informer_matches_pytorch() {
    run(AttnKind::Full, "full");
}

#[test]
fn authors_configuration_has_their_state_dict() {
    let path = fixtures().join("informer_keys.json");
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", path.display()));
    let theirs: BTreeMap<String, serde_json::Value> =
        serde_json::from_str(&text).expect("informer_keys.json is JSON");
    let vs = VarStore::new(Device::Cpu);
    let _net = Informer::new(
        &vs.root(),
        &InformerConfig::authors(40, 20),
        KeySampler::seeded(0),
    )
    .expect("the authors' config is valid");
    let ours: BTreeMap<String, serde_json::Value> = vs
        .variables()
        .into_iter()
        .map(|(k, t)| {
            let dtype = match t.kind() {
                Kind::Float => "float32",
                Kind::Int64 => "int64",
                k => panic!("unexpected dtype {k:?}"),
            };
            (k, serde_json::json!({"shape": t.size(), "dtype": dtype}))
        })
        .collect();
    assert_eq!(ours, theirs);
    println!(
        "the authors' Informer: {} state entries, names, shapes and dtypes as PyTorch's",
        ours.len()
    );
}
