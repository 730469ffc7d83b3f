//! Training-step and loader throughput, to compare with `benches/trainer/torch_baseline.py`.
//!
//! Under torchrun's environment (`WORLD_SIZE` > 1) it is one rank of a data-parallel group
//! (`mcrl_trainer::DataParallel`, the step `mcrl train` takes with several ranks; `--negatives
//! local|global`, default local as PyTorch DDP), `--batch` is per rank, and rank 0 prints the
//! samples/s of all ranks together.
//!
//! ```text
//! cargo run -p mcrl-trainer --example throughput -- \
//!     [--preset swin-nano|swin-micro|swin-t] [--arch paper|reference] [--batch 16] \
//!     [--steps 20] [--warmup 3] [--threads 2] [--device cpu|cuda:0] [--store <root>] \
//!     [--make-store <root> --logs 8 --per-log 64] [--glibc-defaults]
//! ```
//!
//! Like `mcrl-train`, it keeps freed tensor memory in the process
//! (`mcrl_trainer::memory`); `--glibc-defaults` measures without that.
//!
//! `--make-store` first writes a synthetic store (`mcrl_trainer::synthetic`) and times the
//! loader on it.
//!
//! The step is the one `train` runs (forward, symmetric InfoNCE, backward, Adam; with
//! `--grad-clip N` also the clipping) on
//! random inputs already on the device; with `--store` it also times the loader alone over the
//! train split (Parquet read, shuffle, JPEG decode, batching). Prints one JSON line.

use std::time::Instant;

use mcrl_trainer::keep_freed_tensor_memory;
use mcrl_trainer::Adam;
use mcrl_trainer::{parse_device, Backend, DataParallel, Negatives, RankEnv};
use mcrl_trainer::{triplet_files, Loader, LoaderConfig};
use mcrl_trainer::{Arch, Mcrl, ModelConfig, VisionPreset};
use tch::{nn, Kind, Tensor};

fn arg(args: &[String], name: &str) -> Option<String> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
}

/// `--name value`, or `default` when absent.
fn parsed<T: std::str::FromStr>(
    args: &[String],
    name: &str,
    default: &str,
) -> Result<T, Box<dyn std::error::Error>>
where
    T::Err: Into<Box<dyn std::error::Error>>,
{
    arg(args, name)
        .unwrap_or_else(|| default.into())
        .parse()
        .map_err(Into::into)
}

/// The command line.
struct Options {
    preset: VisionPreset,
    arch: Arch,
    grad_clip: Option<f64>,
    batch: i64,
    steps: usize,
    warmup: usize,
    threads: i32,
    device: tch::Device,
    negatives: Negatives,
    glibc_defaults: bool,
}

impl Options {
    fn parse(args: &[String]) -> Result<Options, Box<dyn std::error::Error>> {
        Ok(Options {
            preset: parsed(args, "--preset", "swin-micro")?,
            arch: parsed(args, "--arch", "paper")?,
            grad_clip: arg(args, "--grad-clip").map(|s| s.parse()).transpose()?,
            batch: parsed(args, "--batch", "16")?,
            steps: parsed(args, "--steps", "20")?,
            warmup: parsed(args, "--warmup", "3")?,
            threads: parsed(args, "--threads", "2")?,
            device: parse_device(&arg(args, "--device").unwrap_or_else(|| "cpu".into()))?,
            negatives: parsed(args, "--negatives", "local")?,
            glibc_defaults: args.iter().any(|a| a == "--glibc-defaults"),
        })
    }
}

/// What the timed steps measured.
struct StepTiming {
    samples_per_s: f64,
    /// Milliseconds per step: forward with the loss, backward, optimiser.
    phase_ms: [f64; 3],
    last_loss: f64,
    parameters: i64,
    image_size: (i64, i64),
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let opts = Options::parse(&args)?;
    // As `mcrl-train` does for train/embed/eval/dynamics; `--glibc-defaults` leaves malloc as is.
    let kept_memory = !opts.glibc_defaults && keep_freed_tensor_memory();
    tch::set_num_threads(opts.threads);
    tch::manual_seed(0);
    let mut dp = match RankEnv::from_env()? {
        Some(env) if env.world_size > 1 => Some(DataParallel::join_over(
            &env,
            std::time::Duration::from_secs(300),
            opts.negatives,
            Backend::choose(None, opts.device)?,
        )?),
        _ => None,
    };
    let world = dp.as_ref().map_or(1, DataParallel::world);
    let timing = time_steps(&opts, dp.as_mut(), world)?;
    if dp.as_ref().is_some_and(|d| d.rank() != 0) {
        return Ok(());
    }
    let loader_sps = time_loader(&args, &opts, timing.image_size)?;
    let ms = timing.phase_ms;
    println!(
        "{}",
        serde_json::json!({
            "impl": if kept_memory { "mcrl" } else { "mcrl-glibc-defaults" },
            "version": concat!("mcrl-trainer ", env!("CARGO_PKG_VERSION"), " (tch 0.24, libtorch 2.11)"),
            "preset": opts.preset.name(),
            "arch": opts.arch.name(),
            "grad_clip": opts.grad_clip,
            "batch": opts.batch,
            "world_size": world,
            "negatives": dp.as_ref().map(|d| d.negatives().name()),
            "threads": opts.threads,
            "device": format!("{:?}", opts.device),
            "parameters": timing.parameters,
            "steps": opts.steps,
            "step_samples_per_s": timing.samples_per_s,
            "phase_ms": { "forward": ms[0], "backward": ms[1], "optimizer": ms[2] },
            "loader_samples_per_s": loader_sps,
            "last_loss": timing.last_loss,
        })
    );
    Ok(())
}

/// Times `--steps` training steps after `--warmup` on random inputs already on the device.
fn time_steps(
    opts: &Options,
    mut dp: Option<&mut DataParallel>,
    world: usize,
) -> Result<StepTiming, Box<dyn std::error::Error>> {
    let device = opts.device;
    // Any preset for either arch here: the benchmark compares equal networks, and the
    // authors' module with a smaller Swin is the same code path as with swin-t.
    let cfg = ModelConfig::new(opts.arch, opts.preset, false);
    let vs = nn::VarStore::new(device);
    let model = Mcrl::new(&vs.root(), &cfg);
    let mut opt = Adam::new(&vs, 1e-4);
    let parameters: i64 = vs
        .trainable_variables()
        .iter()
        .map(|t| t.numel() as i64)
        .sum();
    let batch = opts.batch;
    let (h, w) = (cfg.vision.image_height, cfg.vision.image_width);
    let images = Tensor::randint(256, [batch, h, w, 3], (Kind::Uint8, device));
    let state = Tensor::randn([batch, 240, 25], (Kind::Float, device));
    let action = Tensor::randn([batch, 240, 2], (Kind::Float, device));
    let sync = || {
        if device.is_cuda() {
            tch::Cuda::synchronize(0);
        }
    };
    let mut t0 = Instant::now();
    let mut last = 0.0;
    let mut phases = [0f64; 3];
    for i in 0..opts.warmup + opts.steps {
        if i == opts.warmup {
            sync();
            t0 = Instant::now();
            phases = [0.0; 3];
        }
        let tp = Instant::now();
        if let Some(dp) = dp.as_deref_mut() {
            // The whole synced step (forward, gather, loss, backward, all-reduce, Adam) in one
            // phase.
            let loss = dp.batch_loss(&model, &images, &state, &action)?;
            let stepped = dp.step(&mut opt, &loss, opts.grad_clip)?;
            last = stepped.map_or(f64::NAN, |(lv, _)| lv);
            sync();
            phases[0] += tp.elapsed().as_secs_f64();
            continue;
        }
        let e = model.forward(&images, &state, &action, true);
        let loss = model.loss(&e);
        sync();
        phases[0] += tp.elapsed().as_secs_f64();
        let tp = Instant::now();
        opt.zero_grad();
        loss.backward();
        sync();
        phases[1] += tp.elapsed().as_secs_f64();
        let tp = Instant::now();
        if opts.grad_clip.is_some() {
            opt.clip_grad_norm(opts.grad_clip);
        }
        opt.step();
        last = loss.double_value(&[]);
        phases[2] += tp.elapsed().as_secs_f64();
    }
    sync();
    let secs = t0.elapsed().as_secs_f64();
    let steps = opts.steps.max(1) as f64;
    Ok(StepTiming {
        samples_per_s: (opts.steps as f64 * batch as f64 * world as f64) / secs,
        phase_ms: phases.map(|s| 1e3 * s / steps),
        last_loss: last,
        parameters,
        image_size: (h, w),
    })
}

/// Samples/s of the loader alone over the train split of `--store` (or of a synthetic store
/// written first with `--make-store`); `None` without either.
fn time_loader(
    args: &[String],
    opts: &Options,
    (h, w): (i64, i64),
) -> Result<Option<f64>, Box<dyn std::error::Error>> {
    let mut store = arg(args, "--store");
    if let Some(root) = arg(args, "--make-store") {
        let logs: usize = parsed(args, "--logs", "8")?;
        let per_log: usize = parsed(args, "--per-log", "64")?;
        mcrl_trainer::synthetic::make_store(std::path::Path::new(&root), logs, 0, per_log)?;
        store = Some(root);
    }
    let Some(store) = store else {
        return Ok(None);
    };
    let files = triplet_files(std::path::Path::new(&store), &["train".to_string()])?;
    let t = Instant::now();
    let mut n = 0usize;
    let loader = Loader::start(
        files,
        LoaderConfig {
            batch_size: opts.batch as usize,
            shuffle_buffer: 1024,
            seed: 0,
            epoch: 0,
            drop_last: true,
            threads: opts.threads as usize,
            prefetch: 4,
            image_height: h as u32,
            image_width: w as u32,
            share: mcrl_trainer::Share::WHOLE,
            share_len: None,
        },
    )?;
    for b in loader {
        n += b?.len();
    }
    Ok(Some(n as f64 / t.elapsed().as_secs_f64()))
}
