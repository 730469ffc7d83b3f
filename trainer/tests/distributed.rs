//! Data-parallel training steps on libtorch's c10d (SPEC §10), two ranks as two threads of this
//! process, each a member of a real Gloo group over loopback, against one process that trains
//! the same model on the same samples. The CLI's launch, torchrun, faults and resume are tested
//! end to end in the root package's `tests/e2e/distributed.rs`.

use std::net::TcpListener;
use std::time::Duration;

use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use mcrl_trainer::Adam;
use mcrl_trainer::{Arch, DataParallel, Negatives, RankEnv, VisionPreset};
use mcrl_trainer::{Mcrl, ModelConfig};

const STEPS: usize = 3;

/// libtorch's random generator is process-wide and cargo runs tests on threads: each test
/// here seeds it, so they take turns.
static TORCH_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn torch_rng_alone() -> std::sync::MutexGuard<'static, ()> {
    TORCH_RNG.lock().unwrap_or_else(|e| e.into_inner())
}
const BATCH_PER_RANK: i64 = 6;

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

fn rank_env(rank: usize, port: u16) -> RankEnv {
    RankEnv {
        rank,
        world_size: 2,
        local_rank: rank,
        master_addr: "127.0.0.1".into(),
        master_port: port,
        agent_store: false,
        attempt: 0,
    }
}

/// `STEPS` batches of 2 × BATCH_PER_RANK triplets: images (u8), states and actions.
fn batches() -> Vec<(Tensor, Tensor, Tensor)> {
    tch::manual_seed(11);
    let b = 2 * BATCH_PER_RANK;
    (0..STEPS)
        .map(|_| {
            (
                Tensor::randint(255, [b, 28, 112, 3], (Kind::Uint8, Device::Cpu)),
                Tensor::randn([b, 240, 25], (Kind::Float, Device::Cpu)),
                Tensor::randn([b, 240, 2], (Kind::Float, Device::Cpu)),
            )
        })
        .collect()
}

fn model(arch: Arch) -> (VarStore, Mcrl, Adam) {
    tch::manual_seed(5);
    let vs = VarStore::new(Device::Cpu);
    let m = Mcrl::new(
        &vs.root(),
        &ModelConfig::new(arch, VisionPreset::SwinNano, false),
    );
    let mut opt = Adam::new(&vs, 1e-3);
    // Adam's ε is raised from 1e-8 so that the weights can be compared tightly. Adam divides
    // each gradient component by its own magnitude, so float32 noise in a component near
    // zero becomes an update of any size up to lr: a component of 1e-10, which the two
    // summation orders (one backward over 2B against two over B, summed) give as -4.3e-10 and
    // -3.5e-10, moves its weight by 7e-6 with ε = 1e-8, and a Linear's bias just before a
    // BatchNorm has a gradient that is zero but for that noise. With ε = 1e-2 the update is
    // 0.1 · lr · g for such components, and any difference beyond float noise (a wrong scale,
    // a missing rank, the wrong statistics) still stands out. The losses need no such help.
    opt.eps = 1e-2;
    (vs, m, opt)
}

fn half(t: &Tensor, rank: usize) -> Tensor {
    t.narrow(0, rank as i64 * BATCH_PER_RANK, BATCH_PER_RANK)
}

/// What a run gives: the loss of every step, and the trainable weights after the last.
type Trained = (Vec<f64>, Vec<(String, Tensor)>);

fn trainable(vs: &VarStore) -> Vec<(String, Tensor)> {
    let mut v: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .filter(|(_, t)| t.requires_grad())
        .map(|(n, t)| (n, t.detach().copy()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// Per-step losses and final weights of two ranks, each on its half of every batch.
fn two_ranks(arch: Arch, negatives: Negatives, sync_bn: bool) -> Vec<Trained> {
    let data = batches();
    let port = free_port();
    let models: Vec<_> = (0..2).map(|_| model(arch)).collect();
    let handles: Vec<_> = models
        .into_iter()
        .enumerate()
        .map(|(rank, (vs, m, mut opt))| {
            let data: Vec<_> = data
                .iter()
                .map(|(i, s, a)| (half(i, rank), half(s, rank), half(a, rank)))
                .collect();
            std::thread::spawn(move || {
                let mut dp =
                    DataParallel::join(&rank_env(rank, port), Duration::from_secs(60), negatives)
                        .expect("join the group")
                        .with_sync_bn(sync_bn)
                        // Small buckets, so that most start while backward still runs.
                        .with_bucket_bytes(64 << 10);
                dp.broadcast_variables(&vs).expect("broadcast");
                let mut losses = Vec::new();
                for (images, state, action) in &data {
                    dp.broadcast_buffers(&vs).expect("buffers");
                    let loss = dp.batch_loss(&m, images, state, action).expect("loss");
                    let (lv, _) = dp
                        .step(&mut opt, &loss, None)
                        .expect("collectives")
                        .expect("a finite step");
                    losses.push(lv);
                }
                let (buckets, overlapped) = dp.bucket_counts();
                assert!(buckets > 3, "{buckets} buckets");
                // Each bucket's all-reduce started from a hook, before backward returned.
                assert_eq!(overlapped, buckets, "buckets started during backward");
                dp.check_parameters(&vs, 0).expect("the ranks agree");
                (losses, trainable(&vs))
            })
        })
        .collect();
    handles
        .into_iter()
        .map(|h| h.join().expect("rank thread"))
        .collect()
}

fn assert_close(what: &str, a: f64, b: f64) {
    let rel = (a - b).abs() / a.abs().max(b.abs()).max(1e-12);
    assert!(rel <= 1e-5, "{what}: {a} vs {b} (relative {rel:.2e})");
}

/// Every weight as `numpy.allclose(a, b, rtol=1e-5, atol=1e-6)` judges: within 1e-5 relative,
/// with an absolute floor of 1e-6 for weights near zero (where Adam's normalised update turns
/// the float noise of a different summation order into a relative error of any size).
fn assert_weights_close(a: &[(String, Tensor)], b: &[(String, Tensor)]) {
    assert_eq!(a.len(), b.len());
    for ((na, ta), (nb, tb)) in a.iter().zip(b) {
        assert_eq!(na, nb);
        let excess = ((ta - tb).abs() - (tb.abs() * 1e-5 + 1e-6))
            .max()
            .double_value(&[]);
        let diff = (ta - tb).abs().max().double_value(&[]);
        assert!(
            excess <= 0.0,
            "{na}: max difference {diff:.3e} is outside rtol 1e-5, atol 1e-6"
        );
    }
}

/// Every rank took the steps of the one process: each step's loss, and the weights after.
fn assert_ranks_match(what: &str, ranks: &[Trained], (losses, weights): &Trained) {
    for (rank_losses, rank_weights) in ranks {
        assert_eq!(rank_losses.len(), losses.len());
        for (step, (a, b)) in losses.iter().zip(rank_losses).enumerate() {
            assert_close(&format!("{what}: loss of step {step}"), *a, *b);
        }
        assert_weights_close(weights, rank_weights);
    }
}

/// One process over the whole batch, its loss the mean of `info_nce` over each half's rows
/// (what local negatives optimise), or over all rows.
fn one_process_whole_batch(arch: Arch, per_half: bool) -> Trained {
    let (vs, m, mut opt) = model(arch);
    let mut losses = Vec::new();
    for (images, state, action) in batches() {
        let e = m.forward(&images, &state, &action, true);
        let loss = if per_half {
            let halves: Vec<Tensor> = (0..2)
                .map(|r| {
                    mcrl_trainer::info_nce(
                        &half(&e.locomotion, r),
                        &half(&e.scene, r),
                        &m.logit_scale,
                    )
                })
                .collect();
            (&halves[0] + &halves[1]) / 2.0
        } else {
            m.loss(&e)
        };
        let (lv, _) = opt.guarded_step(&loss, None).expect("finite");
        losses.push(lv);
    }
    (losses, trainable(&vs))
}

#[test]
fn two_ranks_with_global_negatives_train_the_model_of_one_process_with_twice_the_batch() {
    let _rng = torch_rng_alone();
    let ranks = two_ranks(Arch::Paper, Negatives::Global, false);
    assert_ranks_match(
        "paper, global",
        &ranks,
        &one_process_whole_batch(Arch::Paper, false),
    );
}

#[test]
fn local_negatives_with_per_rank_batchnorm_equal_one_process_with_a_loss_per_half() {
    // The reference architecture has BatchNorm in its projectors: each rank normalises its own
    // half, and DDP averages the halves' gradients; one process computing the loss and the
    // BatchNorm statistics per half and averaging the two losses is the same objective.
    let _rng = torch_rng_alone();
    let ranks = two_ranks(Arch::Reference, Negatives::Local, false);
    let (vs, m, mut opt) = model(Arch::Reference);
    let mut losses = Vec::new();
    for (images, state, action) in batches() {
        let per_half: Vec<Tensor> = (0..2)
            .map(|r| {
                let e = m.forward(&half(&images, r), &half(&state, r), &half(&action, r), true);
                m.loss(&e)
            })
            .collect();
        let loss = (&per_half[0] + &per_half[1]) / 2.0;
        let (lv, _) = opt.guarded_step(&loss, None).expect("finite");
        losses.push(lv);
    }
    assert_ranks_match(
        "reference, local",
        &ranks,
        &(losses.clone(), trainable(&vs)),
    );
    // Local negatives contrast less: the global objective differs from it.
    let global = two_ranks(Arch::Reference, Negatives::Global, false);
    assert!((global[0].0[0] - losses[0]).abs() > 1e-3);
}

#[test]
fn synchronised_batchnorm_normalises_over_every_ranks_samples() {
    // --sync-bn: the projectors' BatchNorms see the global batch of 2 × 6, forward and
    // backward, as one process's BatchNorm over all 12 samples; the loss stays per rank
    // (local) or global.
    let _rng = torch_rng_alone();
    for (negatives, per_half) in [(Negatives::Local, true), (Negatives::Global, false)] {
        let ranks = two_ranks(Arch::Reference, negatives, true);
        let one = one_process_whole_batch(Arch::Reference, per_half);
        assert_ranks_match(&format!("sync-bn, {negatives:?}"), &ranks, &one);
    }
    // Without it, each rank's BatchNorm sees only its own six samples: another objective.
    let per_rank = two_ranks(Arch::Reference, Negatives::Local, false);
    let (synced, _) = one_process_whole_batch(Arch::Reference, true);
    assert!((per_rank[0].0[0] - synced[0]).abs() > 1e-4);
}

#[test]
fn a_streamed_epoch_is_dealt_out_to_the_ranks_as_the_permuted_one_is() {
    use mcrl_trainer::{triplet_files, Loader, LoaderConfig, Share};
    let dir = tempfile::tempdir().expect("tempdir");
    mcrl_trainer::synthetic::make_store(dir.path(), 2, 0, 21).expect("store");
    let files = triplet_files(dir.path(), &["train".to_string()]).expect("shards");
    let ids = |share: Share, share_len: Option<usize>| -> Vec<String> {
        let cfg = LoaderConfig {
            batch_size: 4,
            shuffle_buffer: 16,
            seed: 3,
            epoch: 1,
            drop_last: false,
            threads: 1,
            prefetch: 2,
            image_height: 28,
            image_width: 112,
            share,
            share_len,
        };
        Loader::start(files.clone(), cfg)
            .expect("loader")
            .flat_map(|b| b.expect("batch").ids)
            .collect()
    };
    let whole = ids(Share::WHOLE, None);
    assert_eq!(whole.len(), 42);
    // 42 samples on 4 ranks: 10 each, dealt from the same shuffled stream.
    let shares: Vec<Vec<String>> = (0..4)
        .map(|rank| ids(Share { rank, world: 4 }, Some(10)))
        .collect();
    for (rank, share) in shares.iter().enumerate() {
        let expected: Vec<String> = whole[..40].iter().skip(rank).step_by(4).cloned().collect();
        assert_eq!(share, &expected, "rank {rank}");
    }
}
