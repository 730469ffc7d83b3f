//! `mcrl train`, `mcrl embed`, `mcrl eval retrieval` on libtorch (the `torch` feature).

use std::path::PathBuf;
use std::process::ExitCode;

use crate::commands::remote::Mirrored;
use clap::{Args, Subcommand};
use mcrl_trainer::launch::{launch, strip_nproc, LaunchSpec};
use mcrl_trainer::{
    Arch, Backend, Negatives, Objective, RankEnv, Shuffle, SimclrLoss, TrainConfig, VisionPreset,
};

/// `--store` and `--work-dir`, shared by train, embed and eval.
#[derive(Args)]
struct StoreArgs {
    /// A folder, file:// URL or s3://bucket/prefix (pulled into --work-dir, results pushed back).
    #[arg(long)]
    store: String,
    /// Local copy of an s3:// store (default: a cache folder named after the URL).
    #[arg(long)]
    work_dir: Option<PathBuf>,
}

impl StoreArgs {
    fn open(&self) -> anyhow::Result<Mirrored> {
        Mirrored::open(&self.store, self.work_dir.as_deref())
    }
}

/// Pretrain the three MCRL4OR encoders on the store's triplets and write embeddings back.
///
/// --arch paper (default) follows the paper's text (SPEC §6): Swin-T with a 2-layer MLP head,
/// IMU2CLIP's sensor encoder with instance normalisation of the input, 2-layer MLP projectors
/// and fusion, symmetric InfoNCE with a learnable temperature, Adam with lr 1e-4 → 1e-3 over
/// 10 epochs then constant, 20 epochs, batch 64. --arch reference is the authors' CLIP4OR module
/// and preprocessing (swin-t only; what their code ran: constant lr 1e-4, 10 epochs) and also
/// exports models/<id>/export/clip4or.safetensors for their PyTorch module. Both shuffle fully
/// every epoch and do not clip gradients unless asked. Checkpoints every epoch under
/// models/<id>/; --resume continues a killed run where it stopped.
///
///   mcrl train --store store/ --model-id m1 --vision swin-micro --epochs 8
///
///   mcrl train --store store/ --model-id m1-mask-a --mask-action      # the "mask a" baseline
///
///   mcrl train --store store/ --model-id ref --arch reference --protocol table1  # Table 1 setup
///
///   mcrl train --store store/ --model-id s1 --objective simclr   # the single-modal baseline
///
/// --objective simclr (the paper's appendix) pretrains the locomotion (state) encoder alone:
/// two views of each state window (normalised per sample and channel; view 1 plus Gaussian
/// noise of variance --simclr-noise-var, 0.001 as the authors' exp.py; view 2 as it is), the
/// same architecture's state encoder and projector, the same schedule; loss NT-Xent over the
/// 2B views at the learnable temperature (--arch paper) or the authors' one-directional
/// cross-entropy at temperature 1 (--arch reference). Such a model writes no embeddings (it
/// has no trained scene encoder); `mcrl dynamics train --encoder` takes it like any other.
///
/// Data-parallel (SPEC §10, docs/distributed.md): --nproc-per-node N starts N ranks here (one
/// per GPU with --device cuda); under torchrun's environment (RANK, WORLD_SIZE, MASTER_ADDR,
/// MASTER_PORT) the process is one rank of that group. --batch-size is per rank.
///
///   mcrl train --store store/ --model-id m1 --nproc-per-node 2 --torch-threads 1
///
///   torchrun --nnodes 2 --nproc-per-node 8 --no-python mcrl-train train --store s3://b/s --model-id m1
#[derive(Args)]
#[command(verbatim_doc_comment)]
pub struct TrainArgs {
    #[command(flatten)]
    store: StoreArgs,
    #[arg(long)]
    model_id: String,
    /// auto (CUDA when available), cpu, cuda or cuda:N.
    #[arg(long, default_value = TrainConfig::DEFAULT_DEVICE)]
    device: String,
    /// paper (the paper's text) or reference (the authors' CLIP4OR module and preprocessing).
    #[arg(long, default_value = TrainConfig::DEFAULT_ARCH.name())]
    arch: Arch,
    /// swin-t (the paper), swin-micro (CPU-sized), swin-nano (tests); --arch reference: swin-t.
    #[arg(long, default_value = TrainConfig::DEFAULT_VISION.name())]
    vision: VisionPreset,
    /// torchvision swin_t ImageNet weights exported as safetensors (swin-t only).
    #[arg(long)]
    pretrained: Option<PathBuf>,
    /// Feed pixels in [0, 1] instead of ImageNet-normalised (--arch paper; the reference
    /// always does).
    #[arg(long)]
    no_imagenet_norm: bool,
    /// Default: 20 (paper), 10 (reference).
    #[arg(long)]
    epochs: Option<usize>,
    #[arg(long, default_value_t = TrainConfig::DEFAULT_BATCH_SIZE)]
    batch_size: usize,
    /// Default: 1e-4 (both).
    #[arg(long)]
    lr_start: Option<f64>,
    /// Default: 1e-3 (paper), 1e-4 (reference: their scheduler never stepped).
    #[arg(long)]
    lr_peak: Option<f64>,
    /// Epochs of the linear warm-up from --lr-start to --lr-peak. Default: 10 (paper), 0.
    #[arg(long)]
    warmup_epochs: Option<usize>,
    /// Train the "mask a" baseline: the action embedding is zeroed in training and queries.
    #[arg(long)]
    mask_action: bool,
    #[arg(long, default_value_t = TrainConfig::DEFAULT_SEED)]
    seed: u64,
    /// Continue from the model's last checkpoint.
    #[arg(long)]
    resume: bool,
    /// Triplets to train on: split names, or <split>:train for the first ¾ of a split in
    /// sorted log order (the reference split).
    #[arg(
        long,
        default_value = TrainConfig::DEFAULT_SPLIT,
        value_delimiter = ',',
        conflicts_with = "protocol"
    )]
    splits: Vec<String>,
    /// table1: train on table1:train, the training part of the reference split of the store
    /// ingested with `mcrl ingest --protocol table1` (README: reproducing Table 1).
    #[arg(long)]
    protocol: Option<Protocol>,
    /// full: a random permutation of the whole training set every epoch (held in memory);
    /// buffer: streamed through --shuffle-buffer samples.
    #[arg(long, default_value = TrainConfig::DEFAULT_SHUFFLE.name())]
    shuffle: Shuffle,
    /// Samples in the shuffle buffer (--shuffle buffer only).
    #[arg(long)]
    shuffle_buffer: Option<usize>,
    /// JPEG decode threads.
    #[arg(long, default_value_t = TrainConfig::DEFAULT_LOADER_THREADS)]
    loader_threads: usize,
    /// libtorch threads (default: libtorch's choice).
    #[arg(long)]
    torch_threads: Option<usize>,
    /// Clip the global gradient norm to this value (default: no clipping, as the paper and
    /// the reference code).
    #[arg(long)]
    grad_clip: Option<f64>,
    /// Stop after this many optimiser steps.
    #[arg(long)]
    max_steps: Option<u64>,
    /// Do not write embeddings after training.
    #[arg(long)]
    no_embed: bool,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    json: bool,
    #[arg(long, short = 'q')]
    quiet: bool,
    /// Start N ranks on this machine that train one model together (one per GPU with
    /// --device cuda, N CPU processes otherwise); each rank's lines are prefixed `[rank R]`.
    #[arg(long, value_name = "N")]
    nproc_per_node: Option<usize>,
    /// With several ranks: global (every rank's embeddings are negatives, so W ranks of B train
    /// the model one process of W·B would) or local (each rank contrasts its own batch, as the
    /// authors' DDP). Default: global for --arch paper, local for --arch reference.
    #[arg(long)]
    negatives: Option<Negatives>,
    /// Seconds a rank waits for the others (rendezvous, each collective) before it stops with
    /// an error that names the lost rank.
    #[arg(long, default_value_t = TrainConfig::DEFAULT_DIST_TIMEOUT_S, value_name = "S")]
    dist_timeout_s: u64,
    /// With several ranks and --arch reference: BatchNorm statistics over the whole global
    /// batch, forward and backward (PyTorch's SyncBatchNorm), instead of per rank.
    #[arg(long)]
    sync_bn: bool,
    /// The collectives' c10d backend: gloo, or nccl (CUDA builds given NCCL's headers;
    /// docs/distributed.md). Default: nccl for CUDA devices when this build has it, else gloo.
    #[arg(long, value_name = "BACKEND")]
    dist_backend: Option<Backend>,
    /// mcrl4or (cross-modal alignment) or simclr (the appendix's single-modal baseline: the
    /// state encoder alone, on two augmented views of each state window).
    #[arg(long, default_value = TrainConfig::DEFAULT_OBJECTIVE.name())]
    objective: Objective,
    /// --objective simclr: nt-xent (SimCLR's, over the 2B views, learnable temperature) or
    /// authors (exp.py: cross-entropy of view 1 against view 2, temperature 1). Default:
    /// nt-xent (--arch paper), authors (--arch reference).
    #[arg(long)]
    simclr_loss: Option<SimclrLoss>,
    /// --objective simclr: variance of the Gaussian noise added to view 1 (normalised units).
    #[arg(long, default_value_t = TrainConfig::DEFAULT_SIMCLR_NOISE_VAR)]
    simclr_noise_var: f64,
    /// Train on logs whose topic map left channels out, with zeros in those channels
    /// (recorded in the model's config; without it such logs are refused).
    #[arg(long, value_name = "zero")]
    fill_absent: Option<mcrl_trainer::FillAbsent>,
}

/// Settings of a published evaluation protocol.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Protocol {
    /// The paper's Table 1 as the reference code ran it (split `table1`, first ¾ / last ¼).
    Table1,
}

impl Protocol {
    fn train_selector(self) -> &'static str {
        match self {
            Protocol::Table1 => "table1:train",
        }
    }

    fn test_selector(self) -> &'static str {
        match self {
            Protocol::Table1 => "table1:test",
        }
    }
}

/// Embed the store's triplets with a trained model, one log at a time.
///
/// Incremental: only logs that have no embeddings of the model yet, or whose triplets or
/// checkpoint changed since, are embedded (each log is published whole); embeddings of logs
/// that are gone are removed. A store still in the single-folder layout is migrated first.
///
///   mcrl embed --store store/ --model-id m1                  # the new and changed logs
///
///   mcrl embed --store store/ --model-id m1 --all            # every log again
///
///   mcrl embed --store store/ --model-id m1 --shard $RANK/4  # one of four GPUs' share
#[derive(Args)]
#[command(verbatim_doc_comment)]
pub struct EmbedArgs {
    #[command(flatten)]
    store: StoreArgs,
    #[arg(long)]
    model_id: String,
    #[arg(long, default_value = TrainConfig::DEFAULT_DEVICE)]
    device: String,
    /// Embed every log again, even those whose embeddings are up to date.
    #[arg(long)]
    all: bool,
    /// Take only this worker's share of the logs: I/N by a stable hash of the log id (the
    /// same hash as `mcrl ingest --shard`).
    #[arg(long, value_name = "I/N")]
    shard: Option<mcrl_ingest::Shard>,
    /// Only this log (repeat for several).
    #[arg(long = "log-id", value_name = "LOG_ID")]
    logs: Vec<String>,
    /// Print the report as JSON on stdout.
    #[arg(long)]
    json: bool,
    /// Start N processes here that split the logs (as --shard R/N each; one per GPU with
    /// --device cuda). Under torchrun's environment, RANK/WORLD_SIZE pick the share.
    #[arg(long, value_name = "N", conflicts_with = "shard")]
    nproc_per_node: Option<usize>,
}

#[derive(Args)]
pub struct EvalArgs {
    #[command(subcommand)]
    what: EvalWhat,
}

#[derive(Subcommand)]
enum EvalWhat {
    Retrieval(RetrievalArgs),
}

/// Rank-1/5/10/50 cross-modal retrieval on the test split (SPEC §7), from stored embeddings,
/// with the random baseline and optionally a "mask a" model, as in the paper's Table 1.
#[derive(Args)]
struct RetrievalArgs {
    #[command(flatten)]
    store: StoreArgs,
    #[arg(long)]
    model_id: String,
    /// A model trained with --mask-action, reported beside.
    #[arg(long)]
    baseline: Option<String>,
    /// A split, or <split>:test for the last ¼ of a split in sorted log order (the reference
    /// split).
    #[arg(long, default_value = "test", conflicts_with = "protocol")]
    split: String,
    /// table1: evaluate on table1:test (15,369 triplets on TartanDrive, as the paper's Table 1).
    #[arg(long)]
    protocol: Option<Protocol>,
    #[arg(long)]
    json: bool,
}

/// The training configuration of the command line; settings that would do nothing under the
/// chosen architecture or shuffle are refused rather than ignored.
fn train_config(a: &TrainArgs, root: &std::path::Path) -> anyhow::Result<TrainConfig> {
    let mut cfg = TrainConfig::for_arch(root, &a.model_id, a.arch);
    if a.arch == Arch::Reference && a.no_imagenet_norm {
        anyhow::bail!("--no-imagenet-norm does nothing under --arch reference, which always feeds [0, 1] pixels; drop it");
    }
    if a.shuffle == Shuffle::Full && a.shuffle_buffer.is_some() {
        anyhow::bail!("--shuffle-buffer applies to --shuffle buffer only (--shuffle full permutes the whole split)");
    }
    cfg.device = a.device.clone();
    cfg.vision = a.vision;
    cfg.pretrained = a.pretrained.clone();
    cfg.imagenet_norm = a.arch == Arch::Paper && !a.no_imagenet_norm;
    if let Some(e) = a.epochs {
        cfg.epochs = e;
    }
    cfg.batch_size = a.batch_size;
    if let Some(v) = a.lr_start {
        cfg.lr_start = v;
    }
    if let Some(v) = a.lr_peak {
        cfg.lr_peak = v;
    }
    if let Some(v) = a.warmup_epochs {
        cfg.warmup_epochs = v;
    }
    cfg.mask_action = a.mask_action;
    cfg.seed = a.seed;
    cfg.resume = a.resume;
    cfg.splits = match a.protocol {
        Some(p) => vec![p.train_selector().to_string()],
        None => a.splits.clone(),
    };
    cfg.shuffle = a.shuffle;
    if let Some(n) = a.shuffle_buffer {
        cfg.shuffle_buffer = n;
    }
    cfg.loader_threads = a.loader_threads.max(1);
    cfg.torch_threads = a.torch_threads;
    cfg.grad_clip = a.grad_clip;
    cfg.max_steps = a.max_steps;
    cfg.progress = !a.quiet && !a.json;
    cfg.embed_after = !a.no_embed;
    cfg.negatives = a.negatives;
    cfg.dist_timeout_s = a.dist_timeout_s;
    cfg.sync_bn = a.sync_bn;
    cfg.dist_backend = a.dist_backend;
    cfg.objective = a.objective;
    cfg.simclr_loss = a.simclr_loss;
    cfg.simclr_noise_var = a.simclr_noise_var;
    cfg.fill_absent = a.fill_absent;
    Ok(cfg)
}

/// Runs this very command as `nproc` ranks (without `--nproc-per-node`) and waits for them.
fn launch_ranks(nproc: usize, json: bool, grace_s: u64) -> anyhow::Result<ExitCode> {
    if std::env::var_os("WORLD_SIZE").is_some() {
        anyhow::bail!("--nproc-per-node starts ranks itself; it cannot run inside a launcher that already set WORLD_SIZE (drop one of the two)");
    }
    let program = std::env::current_exe()?;
    let args: Vec<std::ffi::OsString> = std::env::args_os().skip(1).collect();
    let spec = LaunchSpec {
        program,
        args: strip_nproc(&args),
        nproc,
        raw_rank0_stdout: json,
        grace: std::time::Duration::from_secs(grace_s + 10),
    };
    let outcome = launch(&spec)?;
    Ok(if outcome.success() {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    })
}

/// Whether this process publishes results (rank 0, or a run without a launcher).
fn is_rank_zero() -> anyhow::Result<bool> {
    Ok(RankEnv::from_env()?.is_none_or(|e| e.rank == 0))
}

pub fn run_train(a: TrainArgs) -> anyhow::Result<ExitCode> {
    if let Some(n) = a.nproc_per_node {
        return launch_ranks(n, a.json, a.dist_timeout_s);
    }
    let store = a.store.open()?;
    let cfg = train_config(&a, store.root())?;
    let report = mcrl_trainer::train(&cfg)?;
    if !is_rank_zero()? {
        return Ok(ExitCode::SUCCESS);
    }
    store.push_model(&a.model_id)?;
    if let Some(e) = &report.embed {
        let mut changed = e.logs.clone();
        changed.extend(e.removed.iter().cloned());
        store.push_embeddings(&a.model_id, &changed)?;
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        let ranks = if report.world_size > 1 {
            format!(
                " × {} ranks ({} negatives, batch {} per rank, {} in all; {} triplets an epoch left out)",
                report.world_size,
                report.negatives.name(),
                report.global_batch / report.world_size,
                report.global_batch,
                report.dropped_per_epoch
            )
        } else {
            String::new()
        };
        eprintln!(
            "trained {} on {}{ranks}: {} epochs, {} steps, {:.1} samples/s, {} parameters → {}",
            report.model_id,
            report.device,
            report.epochs_done,
            report.global_step,
            report.samples_per_s,
            report.parameters,
            report.model_dir.display()
        );
        if let Some(e) = &report.embed {
            eprintln!("wrote {} embeddings to {}", e.rows, e.path.display());
        }
    }
    Ok(ExitCode::SUCCESS)
}

pub fn run_embed(a: EmbedArgs) -> anyhow::Result<ExitCode> {
    if let Some(n) = a.nproc_per_node {
        return launch_ranks(n, a.json, 0);
    }
    let store = a.store.open()?;
    let env = RankEnv::from_env()?;
    let shard = match (a.shard, &env) {
        (Some(s), _) => Some((s.index, s.count)),
        (None, Some(e)) if e.world_size > 1 => Some((e.rank as u64, e.world_size as u64)),
        _ => None,
    };
    let device = mcrl_trainer::rank_device_spec(&a.device, env.as_ref())?;
    let opts = mcrl_trainer::EmbedOptions {
        device,
        all: a.all,
        shard,
        logs: a.logs.clone(),
    };
    let report = mcrl_trainer::embed_with(store.root(), &a.model_id, &opts)?;
    let mut changed = report.logs.clone();
    changed.extend(report.removed.iter().cloned());
    if report.migrated > 0 {
        // A migration rewrote every log's folder.
        changed = mcrl_store::Store::at(store.root()).embedded_logs(&a.model_id)?;
        changed.extend(report.removed.iter().cloned());
    }
    store.push_embeddings(&a.model_id, &changed)?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else if report.logs.is_empty() && report.removed.is_empty() && report.migrated == 0 {
        eprintln!(
            "nothing to embed: the embeddings of {} are up to date for all {} logs{} (--all redoes them)",
            report.model_id,
            report.up_to_date,
            shard_note(report.not_in_shard)
        );
    } else {
        if report.migrated > 0 {
            eprintln!(
                "migrated the embeddings of {} logs to the per-log layout",
                report.migrated
            );
        }
        eprintln!(
            "embedded {} logs ({} triplets) with {} in {:.1} s; {} up to date, {} removed{}",
            report.logs.len(),
            report.rows,
            report.model_id,
            report.seconds,
            report.up_to_date,
            report.removed.len(),
            shard_note(report.not_in_shard)
        );
    }
    Ok(ExitCode::SUCCESS)
}

fn shard_note(others: usize) -> String {
    if others == 0 {
        String::new()
    } else {
        format!("; {others} left to other shards")
    }
}

pub fn run_eval(a: EvalArgs) -> anyhow::Result<ExitCode> {
    match a.what {
        EvalWhat::Retrieval(r) => {
            let store = r.store.open()?;
            let split = match r.protocol {
                Some(p) => p.test_selector().to_string(),
                None => r.split.clone(),
            };
            let report = mcrl_trainer::eval_retrieval(
                store.root(),
                &r.model_id,
                r.baseline.as_deref(),
                &split,
            )?;
            // The report is also written as models/<id>/retrieval-<split>.json.
            store.push_model(&r.model_id)?;
            if r.json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                println!("{report}");
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}
