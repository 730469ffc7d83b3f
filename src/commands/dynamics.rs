//! `mcrl dynamics train` and `mcrl dynamics eval`: off-road dynamics prediction (the paper's
//! Task 2, SPEC §8) on the store's frames. They need libtorch, so this module is compiled only
//! with the `torch` feature and runs in `mcrl-train` (listed in `commands/torch.rs`), which
//! `mcrl` execs.

mod imp {
    use std::path::PathBuf;
    use std::process::ExitCode;

    use clap::{Args, Subcommand};
    use mcrl_dynamics::{DynTrainConfig, PredictorKind};
    use mcrl_store::{DynamicsFile, Store, StoreUrl};

    /// Off-road dynamics prediction (paper Task 2, Table 2): predict the next seconds of pose
    /// from the recent history and the planned controls.
    #[derive(Args)]
    pub struct DynamicsArgs {
        #[command(subcommand)]
        what: What,
    }

    #[derive(Subcommand)]
    enum What {
        Train(TrainArgs),
        Eval(EvalArgs),
    }

    /// Fit (kbm) or train (gru, informer) a dynamics predictor on the catalog's train logs,
    /// then predict every sample of the test logs into dynamics/model=<id>/predictions/.
    ///
    /// Samples come from the 40 Hz frames table: --history-s of state and action, then
    /// --horizon-s of future action; the target is the future position and orientation. Adam,
    /// batch 64, a checkpoint per epoch; --resume continues.
    ///
    ///   mcrl dynamics train --store store/ --model-id kbm --predictor kbm
    ///
    ///   mcrl dynamics train --store store/ --model-id gru --predictor gru --epochs 30
    ///
    ///   mcrl dynamics train --store store/ --model-id gru-m1 --predictor gru --encoder m1 --epochs 30
    #[derive(Args)]
    #[command(verbatim_doc_comment)]
    struct TrainArgs {
        /// A local store folder (or file:// URL).
        #[arg(long)]
        store: String,
        #[arg(long)]
        model_id: String,
        /// kbm (kinematic bicycle, fitted), gru (TartanDrive's world model) or informer.
        #[arg(long)]
        predictor: PredictorKind,
        /// MCRL4OR model (models/<id>/) whose frozen locomotion encoder feeds the network.
        #[arg(long)]
        encoder: Option<String>,
        /// Seconds of history (TartanDrive: 2; the paper also reports 4).
        #[arg(long, default_value_t = DynTrainConfig::DEFAULT_HISTORY_S)]
        history_s: f64,
        /// Seconds predicted.
        #[arg(long, default_value_t = DynTrainConfig::DEFAULT_HORIZON_S)]
        horizon_s: f64,
        /// Seconds between the starts of consecutive samples.
        #[arg(long, default_value_t = DynTrainConfig::DEFAULT_STRIDE_S)]
        stride_s: f64,
        /// Epochs (the paper fine-tunes 240).
        #[arg(long, default_value_t = DynTrainConfig::DEFAULT_EPOCHS)]
        epochs: usize,
        #[arg(long, default_value_t = DynTrainConfig::DEFAULT_BATCH_SIZE)]
        batch_size: usize,
        #[arg(long, default_value_t = DynTrainConfig::DEFAULT_LR)]
        lr: f64,
        /// KBM integration step in seconds (a whole fraction of the 25 ms frame).
        #[arg(long, default_value_t = DynTrainConfig::DEFAULT_DT)]
        dt: f64,
        #[arg(long, default_value_t = DynTrainConfig::DEFAULT_SEED)]
        seed: u64,
        /// Continue the model's last checkpoint.
        #[arg(long)]
        resume: bool,
        /// auto (CUDA when available), cpu, cuda or cuda:N.
        #[arg(long, default_value = DynTrainConfig::DEFAULT_DEVICE)]
        device: String,
        /// Splits of the catalog to train on.
        #[arg(long, default_value = DynTrainConfig::DEFAULT_TRAIN_SPLIT, value_delimiter = ',')]
        train_split: Vec<String>,
        /// Splits of the catalog to predict and evaluate.
        #[arg(long, default_value = DynTrainConfig::DEFAULT_TEST_SPLIT, value_delimiter = ',')]
        test_split: Vec<String>,
        /// Gradient-norm clip (0 disables).
        #[arg(long, default_value_t = DynTrainConfig::DEFAULT_GRAD_CLIP)]
        grad_clip: f64,
        /// libtorch threads; 0 is libtorch's choice (one per core). The networks are small, so
        /// one thread is usually fastest on a shared CPU.
        #[arg(long, default_value_t = DynTrainConfig::DEFAULT_TORCH_THREADS)]
        torch_threads: usize,
        /// Print the report as JSON on stdout.
        #[arg(long)]
        json: bool,
        #[arg(long, short = 'q')]
        quiet: bool,
    }

    /// The paper's Table 2 for a dynamics model (and --baseline models) on its stored test
    /// predictions, with "hold still" and "constant velocity" beside it.
    #[derive(Args)]
    struct EvalArgs {
        #[arg(long)]
        store: String,
        #[arg(long)]
        model_id: String,
        /// Other dynamics models to report on the same samples (repeat or comma-separate).
        #[arg(long, value_delimiter = ',')]
        baseline: Vec<String>,
        #[arg(long)]
        json: bool,
    }

    fn local(store: &str) -> anyhow::Result<PathBuf> {
        match StoreUrl::parse(store)? {
            StoreUrl::Local(p) => Ok(p),
            _ => anyhow::bail!(
                "mcrl dynamics needs a local store folder, not {store}; pull it first (e.g. run \
                 `mcrl train --store {store} --work-dir DIR` or copy it) and pass the folder"
            ),
        }
    }

    pub fn run(a: DynamicsArgs) -> anyhow::Result<ExitCode> {
        match a.what {
            What::Train(t) => train(t),
            What::Eval(e) => eval(e),
        }
    }

    fn train(a: TrainArgs) -> anyhow::Result<ExitCode> {
        let mut cfg = DynTrainConfig::new(local(&a.store)?, &a.model_id, a.predictor);
        cfg.encoder = a.encoder;
        cfg.history_s = a.history_s;
        cfg.horizon_s = a.horizon_s;
        cfg.stride_s = a.stride_s;
        cfg.epochs = a.epochs;
        cfg.batch_size = a.batch_size;
        cfg.lr = a.lr;
        cfg.dt = a.dt;
        cfg.seed = a.seed;
        cfg.resume = a.resume;
        cfg.device = a.device;
        cfg.train_splits = a.train_split;
        cfg.test_splits = a.test_split;
        cfg.grad_clip = (a.grad_clip > 0.0).then_some(a.grad_clip);
        cfg.torch_threads = (a.torch_threads > 0).then_some(a.torch_threads);
        cfg.progress = !a.quiet && !a.json;
        let r = mcrl_dynamics::train(&cfg)?;
        if a.json {
            println!("{}", serde_json::to_string_pretty(&r)?);
            return Ok(ExitCode::SUCCESS);
        }
        if !a.quiet {
            eprintln!(
                "{} {}{}: {} train samples from {} logs, {} epochs done ({} parameters), {} test samples predicted, {:.1} s",
                r.predictor.name(),
                r.model_id,
                r.encoder.as_deref().map(|m| format!(" (frozen encoder of {m})")).unwrap_or_default(),
                r.train_samples,
                r.train_logs,
                r.epochs_done,
                r.parameters,
                r.test_samples,
                r.seconds
            );
            if let Some(k) = &r.kbm {
                let p = &k.params;
                eprintln!(
                    "KBM fit: L {:.3} m, K_s {:.3} rad, δ_max {:.3} rad, k_u {:.3} m/s², k_v {:.3} 1/s, k_0 {:.3} m/s² (R² longitudinal {:.3}, lateral {:.3})",
                    p.wheelbase_m, p.steer_gain_rad, p.steer_limit_rad, p.accel_per_throttle,
                    p.drag_per_speed, p.resistance, k.r2_longitudinal, k.r2_lateral
                );
            }
            if let Some(m) = r.metrics.last() {
                eprintln!(
                    "last epoch: loss {:.5}, {:.0} samples/s",
                    m.loss_mean, m.samples_per_s
                );
            }
        }
        println!("{}", r.report);
        Ok(ExitCode::SUCCESS)
    }

    fn eval(a: EvalArgs) -> anyhow::Result<ExitCode> {
        let store = Store::open_existing(local(&a.store)?)?;
        let report = mcrl_dynamics::evaluate(&store, &a.model_id, &a.baseline)?;
        let json = serde_json::to_string_pretty(&report)?;
        store
            .dynamics(&a.model_id)?
            .write(DynamicsFile::Report, json.as_bytes())?;
        if a.json {
            println!("{json}");
        } else {
            println!("{report}");
        }
        Ok(ExitCode::SUCCESS)
    }
}

pub use imp::*;
