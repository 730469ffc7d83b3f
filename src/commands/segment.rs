//! `mcrl segment train` and `mcrl segment eval`: off-road freespace segmentation (the paper's
//! Task 3, Table 3, SPEC §9) on data in ORFD's layout. They need libtorch, so this module is
//! compiled into `mcrl-train` only (listed in `commands/torch.rs`); `mcrl` execs it.

mod imp {
    use std::path::PathBuf;
    use std::process::ExitCode;

    use clap::{Args, Subcommand, ValueEnum};
    use mcrl_segment::{Init, NormalInput, OptimizerKind, SegEvalConfig, SegTrainConfig};
    use mcrl_store::StoreUrl;
    use mcrl_trainer::VisionPreset;

    /// Freespace segmentation (paper Task 3, Table 3): which pixels of a camera image are
    /// ground the vehicle can drive on, learned on ORFD-layout data with OFF-Net's network on
    /// a Swin backbone that starts from an MCRL4OR vision encoder, ImageNet weights or random.
    ///
    /// No ORFD at hand? `mcrl synth --orfd DIR` writes a synthetic one.
    #[derive(Args)]
    pub struct SegmentArgs {
        #[command(subcommand)]
        what: What,
    }

    #[derive(Subcommand)]
    enum What {
        Train(TrainArgs),
        Eval(EvalArgs),
    }

    #[derive(Clone, Copy, ValueEnum)]
    enum Preset {
        /// The paper's setup: Swin-T, 640×352, batch 12, 30 epochs, SGD 1e-3 (a GPU's work).
        Paper,
        /// A CPU run of a few minutes: swin-nano, 128×64, batch 8, 6 epochs, AdamW 2e-3.
        Tiny,
    }

    #[derive(Clone, Copy, ValueEnum)]
    enum NormalArg {
        Auto,
        On,
        Off,
    }

    #[derive(Clone, Copy, ValueEnum)]
    enum OptimizerArg {
        Sgd,
        Adamw,
    }

    /// Train OFF-Net on DIR/training/ (validation metrics per epoch from DIR/validation/) and
    /// write it to <store>/segmentation/model=<id>/.
    ///
    /// DIR is in ORFD's layout: <split>/<sequence>/image_data/<name>.png, the label
    /// gt_image/<name>_fillcolor.png (white = traversable), and optionally dense_depth/ and
    /// calib/, from which surface normals feed the network's second input (--normal).
    ///
    /// --init picks the backbone's start: MODEL_ID (the vision encoder of an mcrl model in
    /// --store, which also fixes the backbone's size), random, or a safetensors FILE of
    /// torchvision's swin_t ImageNet weights. Flags given explicitly override the preset's.
    ///
    ///   mcrl synth --orfd orfd/
    ///
    ///   mcrl segment train --data orfd/ --store store/ --model-id seg-mcrl --init demo --preset tiny
    ///
    ///   mcrl segment train --data ORFD/ --store store/ --model-id seg-imagenet --init swin_t.safetensors
    #[derive(Args)]
    #[command(verbatim_doc_comment)]
    struct TrainArgs {
        /// The dataset folder (ORFD's layout).
        #[arg(long)]
        data: PathBuf,
        /// A local store folder (or file:// URL): the init model is read from it, the
        /// segmentation model written to it.
        #[arg(long)]
        store: String,
        /// The model's name: it is written to <store>/segmentation/model=<id>/.
        #[arg(long)]
        model_id: String,
        /// MODEL_ID, random or FILE.safetensors.
        #[arg(long)]
        init: Init,
        #[arg(long, value_enum, default_value = "paper")]
        preset: Preset,
        /// Backbone size when --init is not a model: swin-t, swin-micro or swin-nano.
        #[arg(long)]
        backbone: Option<VisionPreset>,
        /// Network input width in pixels (a multiple of 32).
        #[arg(long)]
        width: Option<i64>,
        /// Network input height in pixels (a multiple of 32).
        #[arg(long)]
        height: Option<i64>,
        /// Decoder channels (OFF-Net: 256).
        #[arg(long)]
        decoder_dim: Option<i64>,
        /// Surface normals as a second input: auto (when every training image has depth).
        #[arg(long, value_enum, default_value = "auto")]
        normal: NormalArg,
        #[arg(long)]
        epochs: Option<usize>,
        #[arg(long)]
        batch_size: Option<usize>,
        #[arg(long)]
        lr: Option<f64>,
        #[arg(long, value_enum)]
        optimizer: Option<OptimizerArg>,
        #[arg(long)]
        weight_decay: Option<f64>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// auto (CUDA when available), cpu, cuda or cuda:N.
        #[arg(long, default_value = "auto")]
        device: String,
        /// libtorch threads; 0 is libtorch's choice (one per core).
        #[arg(long, default_value_t = 0)]
        torch_threads: usize,
        /// Print the training report as JSON on stdout.
        #[arg(long)]
        json: bool,
        #[arg(long, short = 'q')]
        quiet: bool,
    }

    /// Table 3 for a segmentation model on DIR/testing/: accuracy, precision, recall, F-score
    /// and IoU of the traversable class, pixel-wise over every test image at its own size.
    /// Each predicted mask is written as <store>/segmentation/model=<id>/predictions/
    /// <sequence>/<name>.png (white = traversable), metrics.json beside config.json.
    /// --baseline models are evaluated the same way and printed as rows of the same table.
    ///
    ///   mcrl segment eval --data orfd/ --store store/ --model-id seg-mcrl --baseline seg-random
    #[derive(Args)]
    #[command(verbatim_doc_comment)]
    struct EvalArgs {
        #[arg(long)]
        data: PathBuf,
        #[arg(long)]
        store: String,
        #[arg(long)]
        model_id: String,
        /// Other segmentation models to evaluate on the same images (repeat or comma-separate).
        #[arg(long, value_delimiter = ',')]
        baseline: Vec<String>,
        #[arg(long, default_value = "auto")]
        device: String,
        /// Print the model's report as JSON (keys accuracy, precision, recall, f_score, iou, …).
        #[arg(long)]
        json: bool,
        #[arg(long, short = 'q')]
        quiet: bool,
    }

    fn local(store: &str) -> anyhow::Result<PathBuf> {
        match StoreUrl::parse(store)? {
            StoreUrl::Local(p) => Ok(p),
            _ => anyhow::bail!(
                "mcrl segment needs a local store folder, not {store}; copy the store locally and pass the folder"
            ),
        }
    }

    pub fn run(a: SegmentArgs) -> anyhow::Result<ExitCode> {
        match a.what {
            What::Train(t) => train(t),
            What::Eval(e) => eval(e),
        }
    }

    fn config(a: &TrainArgs) -> anyhow::Result<SegTrainConfig> {
        let store = local(&a.store)?;
        let preset = match a.preset {
            Preset::Paper => SegTrainConfig::paper,
            Preset::Tiny => SegTrainConfig::tiny,
        };
        let mut c = preset(a.data.clone(), store, &a.model_id, a.init.clone());
        c.backbone = a.backbone.unwrap_or(c.backbone);
        c.input_width = a.width.unwrap_or(c.input_width);
        c.input_height = a.height.unwrap_or(c.input_height);
        c.decoder_dim = a.decoder_dim.unwrap_or(c.decoder_dim);
        c.normal = match a.normal {
            NormalArg::Auto => NormalInput::Auto,
            NormalArg::On => NormalInput::On,
            NormalArg::Off => NormalInput::Off,
        };
        c.epochs = a.epochs.unwrap_or(c.epochs);
        c.batch_size = a.batch_size.unwrap_or(c.batch_size);
        c.lr = a.lr.unwrap_or(c.lr);
        c.optimizer = match a.optimizer {
            Some(OptimizerArg::Sgd) => OptimizerKind::Sgd,
            Some(OptimizerArg::Adamw) => OptimizerKind::Adamw,
            None => c.optimizer,
        };
        c.weight_decay = a.weight_decay.unwrap_or(c.weight_decay);
        c.seed = a.seed;
        c.device = a.device.clone();
        c.progress = !a.quiet && !a.json;
        c.torch_threads = (a.torch_threads > 0).then_some(a.torch_threads);
        Ok(c)
    }

    fn train(a: TrainArgs) -> anyhow::Result<ExitCode> {
        let r = mcrl_segment::train(&config(&a)?)?;
        if a.json {
            println!("{}", serde_json::to_string_pretty(&r)?);
        } else if !a.quiet {
            let last = r.epochs.last();
            eprintln!(
                "segmentation model {} ({}, backbone {} from {}{}): {} epochs on {} training images, {} parameters, {:.1} s",
                r.model_id,
                if r.network.use_normal { "RGB + surface normal" } else { "RGB" },
                r.network.backbone_preset.name(),
                r.init,
                if r.backbone_tensors_loaded > 0 { format!(", {} tensors", r.backbone_tensors_loaded) } else { String::new() },
                r.epochs.len(),
                r.train_images,
                r.parameters,
                r.seconds
            );
            if let Some(e) = last {
                let val = e.validation.map(|m| {
                    format!(
                        ", validation F-score {:.2} %, IoU {:.2} %",
                        100.0 * m.f_score,
                        100.0 * m.iou
                    )
                });
                eprintln!("last epoch: loss {:.4}{}", e.loss, val.unwrap_or_default());
            }
        }
        Ok(ExitCode::SUCCESS)
    }

    fn eval(a: EvalArgs) -> anyhow::Result<ExitCode> {
        let store = local(&a.store)?;
        let mut reports = Vec::with_capacity(1 + a.baseline.len());
        for id in std::iter::once(&a.model_id).chain(&a.baseline) {
            reports.push(mcrl_segment::evaluate(&SegEvalConfig {
                data: a.data.clone(),
                store: store.clone(),
                model_id: id.clone(),
                device: a.device.clone(),
                progress: !a.quiet && !a.json,
            })?);
        }
        if a.json {
            println!("{}", serde_json::to_string_pretty(&reports[0])?);
        } else {
            println!("{}", mcrl_segment::table(&reports));
        }
        Ok(ExitCode::SUCCESS)
    }
}

pub use imp::*;
