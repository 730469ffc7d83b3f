//! A documented run on synthetic data: writes a store (`mcrl_trainer::synthetic`), trains the
//! model and its "mask a" baseline the same way, embeds, and prints the Table-1-style report.
//!
//! ```text
//! cargo run -p mcrl-trainer --example demo -- --store /tmp/mcrl-demo \
//!     [--arch paper|reference] [--preset swin-nano|swin-micro] [--train-logs 40] \
//!     [--test-logs 8] [--per-log 32] [--epochs 10] [--batch 32] [--threads 2]
//! ```
//!
//! `--arch reference` needs `--preset swin-t` (the authors' module is swin-t only).
//!
//! ```text
//! ```

use std::path::PathBuf;

use mcrl_trainer::{eval_retrieval, synthetic, train, Arch, TrainConfig};

fn arg(args: &[String], name: &str, default: &str) -> String {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
        .unwrap_or_else(|| default.to_string())
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let store = PathBuf::from(arg(&args, "--store", "/tmp/mcrl-demo"));
    let per_log: usize = arg(&args, "--per-log", "32").parse()?;
    if !store.join("triplets").is_dir() {
        synthetic::make_store(
            &store,
            arg(&args, "--train-logs", "40").parse()?,
            arg(&args, "--test-logs", "8").parse()?,
            per_log,
        )?;
    }
    let arch: Arch = arg(&args, "--arch", "paper").parse()?;
    let mut cfg = TrainConfig::for_arch(&store, "demo", arch);
    cfg.vision = arg(&args, "--preset", "swin-nano").parse()?;
    cfg.lr_start = 1e-4;
    cfg.lr_peak = 1e-3;
    cfg.epochs = arg(&args, "--epochs", "10").parse()?;
    cfg.batch_size = arg(&args, "--batch", "32").parse()?;
    cfg.warmup_epochs = cfg.epochs / 2;
    cfg.torch_threads = Some(arg(&args, "--threads", "2").parse()?);
    cfg.device = arg(&args, "--device", "auto");
    cfg.resume = true;
    let ours = train(&cfg)?;
    let mut masked = cfg.clone();
    masked.model_id = "demo-mask-a".into();
    masked.mask_action = true;
    let base = train(&masked)?;
    let report = eval_retrieval(&store, "demo", Some("demo-mask-a"), "test")?;
    println!("{report}");
    for (name, r) in [("ours", &ours), ("mask a", &base)] {
        let last = r.metrics.last();
        println!(
            "{name}: {} epochs, {} steps, {:.1} samples/s, final loss {:.4}, {} parameters",
            r.epochs_done,
            r.global_step,
            r.samples_per_s,
            last.map(|m| m.loss_mean).unwrap_or(f64::NAN),
            r.parameters
        );
    }
    Ok(())
}
