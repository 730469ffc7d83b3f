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

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let preset: VisionPreset = arg(&args, "--preset")
        .unwrap_or_else(|| "swin-micro".into())
        .parse()?;
    let arch: Arch = arg(&args, "--arch")
        .unwrap_or_else(|| "paper".into())
        .parse()?;
    let grad_clip: Option<f64> = arg(&args, "--grad-clip").map(|s| s.parse()).transpose()?;
    let batch: i64 = arg(&args, "--batch")
        .unwrap_or_else(|| "16".into())
        .parse()?;
    let steps: usize = arg(&args, "--steps")
        .unwrap_or_else(|| "20".into())
        .parse()?;
    let warmup: usize = arg(&args, "--warmup")
        .unwrap_or_else(|| "3".into())
        .parse()?;
    let threads: i32 = arg(&args, "--threads")
        .unwrap_or_else(|| "2".into())
        .parse()?;
    let device = parse_device(&arg(&args, "--device").unwrap_or_else(|| "cpu".into()))?;
    // As `mcrl-train` does for train/embed/eval/dynamics; `--glibc-defaults` leaves malloc as is.
    let kept_memory = !args.iter().any(|a| a == "--glibc-defaults") && keep_freed_tensor_memory();
    tch::set_num_threads(threads);
    tch::manual_seed(0);
    let negatives: Negatives = arg(&args, "--negatives")
        .unwrap_or_else(|| "local".into())
        .parse()?;
    let mut dp = match RankEnv::from_env()? {
        Some(env) if env.world_size > 1 => Some(DataParallel::join_over(
            &env,
            std::time::Duration::from_secs(300),
            negatives,
            Backend::choose(None, device)?,
        )?),
        _ => None,
    };
    let world = dp.as_ref().map_or(1, DataParallel::world);

    // Any preset for either arch here: the benchmark compares equal networks, and the
    // authors' module with a smaller Swin is the same code path as with swin-t.
    let cfg = ModelConfig::new(arch, preset, false);
    let vs = nn::VarStore::new(device);
    let model = Mcrl::new(&vs.root(), &cfg);
    let mut opt = Adam::new(&vs, 1e-4);
    let params: i64 = vs
        .trainable_variables()
        .iter()
        .map(|t| t.numel() as i64)
        .sum();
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
    // Seconds per phase over the timed steps: forward with the loss, backward, optimiser.
    let mut phases = [0f64; 3];
    for i in 0..warmup + steps {
        if i == warmup {
            sync();
            t0 = Instant::now();
            phases = [0.0; 3];
        }
        let tp = Instant::now();
        if let Some(dp) = dp.as_mut() {
            // The whole synced step (forward, gather, loss, backward, all-reduce, Adam) in one
            // phase.
            let loss = dp.batch_loss(&model, &images, &state, &action)?;
            let stepped = dp.step(&mut opt, &loss, grad_clip)?;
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
        if grad_clip.is_some() {
            opt.clip_grad_norm(grad_clip);
        }
        opt.step();
        last = loss.double_value(&[]);
        phases[2] += tp.elapsed().as_secs_f64();
    }
    sync();
    let secs = t0.elapsed().as_secs_f64();
    let ms = |s: f64| 1e3 * s / steps.max(1) as f64;
    let step_sps = (steps as f64 * batch as f64 * world as f64) / secs;
    if dp.as_ref().is_some_and(|d| d.rank() != 0) {
        return Ok(());
    }

    let mut store = arg(&args, "--store");
    if let Some(root) = arg(&args, "--make-store") {
        let logs: usize = arg(&args, "--logs").unwrap_or_else(|| "8".into()).parse()?;
        let per_log: usize = arg(&args, "--per-log")
            .unwrap_or_else(|| "64".into())
            .parse()?;
        mcrl_trainer::synthetic::make_store(std::path::Path::new(&root), logs, 0, per_log)?;
        store = Some(root);
    }
    let mut loader_sps = None;
    if let Some(store) = store {
        let files = triplet_files(std::path::Path::new(&store), &["train".to_string()])?;
        let t = Instant::now();
        let mut n = 0usize;
        for b in Loader::start(
            files,
            LoaderConfig {
                batch_size: batch as usize,
                shuffle_buffer: 1024,
                seed: 0,
                epoch: 0,
                drop_last: true,
                threads: threads as usize,
                prefetch: 4,
                image_height: h as u32,
                image_width: w as u32,
                share: mcrl_trainer::Share::WHOLE,
                share_len: None,
            },
        )? {
            n += b?.len();
        }
        loader_sps = Some(n as f64 / t.elapsed().as_secs_f64());
    }
    println!(
        "{}",
        serde_json::json!({
            "impl": if kept_memory { "mcrl" } else { "mcrl-glibc-defaults" },
            "version": concat!("mcrl-trainer ", env!("CARGO_PKG_VERSION"), " (tch 0.24, libtorch 2.11)"),
            "preset": preset.name(),
            "arch": arch.name(),
            "grad_clip": grad_clip,
            "batch": batch,
            "world_size": world,
            "negatives": dp.as_ref().map(|d| d.negatives().name()),
            "threads": threads,
            "device": format!("{device:?}"),
            "parameters": params,
            "steps": steps,
            "step_samples_per_s": step_sps,
            "phase_ms": {
                "forward": ms(phases[0]),
                "backward": ms(phases[1]),
                "optimizer": ms(phases[2]),
            },
            "loader_samples_per_s": loader_sps,
            "last_loss": last,
        })
    );
    Ok(())
}
