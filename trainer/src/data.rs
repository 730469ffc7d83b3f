//! Streaming loader of the store's triplet shards (SPEC §5): Parquet files of the chosen splits
//! are read row group by row group (only the columns training needs), passed through a seeded
//! shuffle buffer, batched, their JPEGs decoded on a rayon pool, and the batches handed over a
//! bounded channel by a background thread so the training step never waits on I/O when the
//! loader keeps up. With [`Loader::from_memory`] the split is held in memory (read once) and
//! every epoch is a full random permutation, as the paper's and the reference code's
//! `DataLoader(shuffle=True)`. The order of samples is a pure function of (seed, epoch).

use std::path::{Path, PathBuf};
use std::sync::mpsc::{sync_channel, Receiver, SyncSender};
use std::sync::Arc;
use std::thread::JoinHandle;

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use tch::Tensor;

use mcrl_schemas::channels::{N_ACTION, N_STATE, WINDOW_FRAMES};
use mcrl_store::Store;

use crate::error::TrainError;

/// One triplet shard of the store (its split, log and file), as the store lists it.
pub use mcrl_store::TripletFile;

/// The Parquet shards of `splits` in a stable order (split, log, file name). Hidden and
/// underscore-prefixed names (staging, `_SUCCESS`) are skipped.
pub fn triplet_files(root: &Path, splits: &[String]) -> Result<Vec<TripletFile>, TrainError> {
    if splits.is_empty() {
        return Ok(Vec::new());
    }
    Ok(Store::at(root).triplet_shards(splits)?)
}

/// A triplet as stored: JPEG bytes and the raw state/action windows.
pub type RawTriplet = mcrl_store::TrainingRow;

const STATE_LEN: usize = WINDOW_FRAMES * N_STATE;
const ACTION_LEN: usize = WINDOW_FRAMES * N_ACTION;

/// Reads every triplet of one shard, `batch_rows` rows at a time (the store streams it row
/// group by row group), calling `f` on each chunk.
pub fn read_triplets(
    path: &Path,
    batch_rows: usize,
    mut f: impl FnMut(Vec<RawTriplet>) -> Result<(), TrainError>,
) -> Result<(), TrainError> {
    for rows in mcrl_store::training_rows(path, batch_rows.max(1))? {
        f(rows?)?;
    }
    Ok(())
}

/// Decodes a stored JPEG to RGB u8, H×W×3, resized to (height, width) when it differs.
pub fn decode_image(jpeg: &[u8], height: u32, width: u32) -> Result<Vec<u8>, String> {
    let img = image::load_from_memory_with_format(jpeg, image::ImageFormat::Jpeg)
        .map_err(|e| format!("its image is not a decodable JPEG ({e})"))?
        .to_rgb8();
    let img = if img.width() != width || img.height() != height {
        image::imageops::resize(&img, width, height, image::imageops::FilterType::Triangle)
    } else {
        img
    };
    Ok(img.into_raw())
}

/// A decoded batch on the CPU: images u8 (B, H, W, 3), states (B, 240, 25), actions (B, 240, 2).
#[derive(Debug)]
pub struct Batch {
    pub ids: Vec<String>,
    pub images: Tensor,
    pub state: Tensor,
    pub action: Tensor,
}

impl Batch {
    pub fn len(&self) -> usize {
        self.ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }
}

/// Decodes raw triplets into a batch (JPEGs in parallel on the current rayon pool).
pub fn make_batch(raw: Vec<RawTriplet>, height: u32, width: u32) -> Result<Batch, TrainError> {
    let refs: Vec<&RawTriplet> = raw.iter().collect();
    make_batch_of(&refs, height, width)
}

/// [`make_batch`] of borrowed triplets (the in-memory loader's).
pub fn make_batch_of(raw: &[&RawTriplet], height: u32, width: u32) -> Result<Batch, TrainError> {
    let decoded: Vec<Result<Vec<u8>, TrainError>> = raw
        .par_iter()
        .map(|t| {
            decode_image(&t.jpeg, height, width).map_err(|reason| TrainError::BadTriplet {
                path: PathBuf::new(),
                triplet_id: t.id.clone(),
                reason,
            })
        })
        .collect();
    let b = raw.len() as i64;
    let mut pixels = Vec::with_capacity(raw.len() * (height * width * 3) as usize);
    for d in decoded {
        pixels.extend_from_slice(&d?);
    }
    let mut state = Vec::with_capacity(raw.len() * STATE_LEN);
    let mut action = Vec::with_capacity(raw.len() * ACTION_LEN);
    let mut ids = Vec::with_capacity(raw.len());
    for t in raw {
        state.extend_from_slice(&t.state);
        action.extend_from_slice(&t.action);
        ids.push(t.id.clone());
    }
    let w = WINDOW_FRAMES as i64;
    Ok(Batch {
        ids,
        images: Tensor::from_slice(&pixels).view([b, height as i64, width as i64, 3]),
        state: Tensor::from_slice(&state).view([b, w, N_STATE as i64]),
        action: Tensor::from_slice(&action).view([b, w, N_ACTION as i64]),
    })
}

/// Reads every selected triplet of `files` into memory, in file order (JPEGs stay compressed).
pub fn load_all(files: &[TripletFile]) -> Result<Vec<RawTriplet>, TrainError> {
    let mut out = Vec::new();
    for file in files {
        let mut row = 0u64;
        read_triplets(&file.path, 256, |rows| {
            for t in rows {
                if file.rows.as_ref().is_none_or(|r| r.contains(&row)) {
                    out.push(t);
                }
                row += 1;
            }
            Ok(())
        })?;
    }
    Ok(out)
}

/// Which part of each epoch's sample order this process trains on: DistributedSampler's rule,
/// positions `rank, rank + world, …` of the order cut to a multiple of `world`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Share {
    pub rank: usize,
    pub world: usize,
}

impl Share {
    /// One process, every sample.
    pub const WHOLE: Share = Share { rank: 0, world: 1 };

    /// The share of `order`, given `total` samples in all (the order cut to ⌊total/world⌋·world).
    pub fn of<T: Copy>(self, order: &[T]) -> Vec<T> {
        let kept = order.len() / self.world * self.world;
        order[..kept]
            .iter()
            .skip(self.rank)
            .step_by(self.world)
            .copied()
            .collect()
    }
}

/// How one pass over the shards is read.
#[derive(Clone, Debug)]
pub struct LoaderConfig {
    pub batch_size: usize,
    /// Samples held for shuffling; 0 or 1 keeps the stored order (and the file order).
    pub shuffle_buffer: usize,
    pub seed: u64,
    pub epoch: usize,
    /// Drop a last incomplete batch (training: InfoNCE and BatchNorm want full batches).
    pub drop_last: bool,
    pub threads: usize,
    /// Batches decoded ahead of the consumer.
    pub prefetch: usize,
    pub image_height: u32,
    pub image_width: u32,
    /// This rank's share of the samples.
    pub share: Share,
    /// Samples this rank takes from a streamed epoch (⌊N/world⌋, so that every rank takes as
    /// many steps); None: all it is given.
    pub share_len: Option<usize>,
}

/// The background loader of one epoch; iterate it for batches.
pub struct Loader {
    rx: Receiver<Result<Batch, TrainError>>,
    handle: Option<JoinHandle<()>>,
}

fn epoch_rng(seed: u64, epoch: usize) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (epoch as u64 + 1))
}

impl Loader {
    pub fn start(files: Vec<TripletFile>, cfg: LoaderConfig) -> Result<Self, TrainError> {
        Self::spawn(cfg, move |cfg, tx| {
            let result = run_loader(files, cfg, &mut |b| tx.send(Ok(b)).is_ok());
            if let Err(e) = result {
                let _ = tx.send(Err(e));
            }
        })
    }

    /// One epoch over triplets held in memory, in a full random permutation of (seed, epoch)
    /// (`cfg.shuffle_buffer` is not used).
    pub fn from_memory(data: Arc<Vec<RawTriplet>>, cfg: LoaderConfig) -> Result<Self, TrainError> {
        Self::spawn(cfg, move |cfg, tx| {
            let mut order: Vec<usize> = (0..data.len()).collect();
            order.shuffle(&mut epoch_rng(cfg.seed, cfg.epoch));
            let order = cfg.share.of(&order);
            for chunk in order.chunks(cfg.batch_size) {
                if chunk.len() < cfg.batch_size && cfg.drop_last {
                    break;
                }
                let rows: Vec<&RawTriplet> = chunk.iter().map(|&i| &data[i]).collect();
                let batch = make_batch_of(&rows, cfg.image_height, cfg.image_width);
                let failed = batch.is_err();
                if tx.send(batch).is_err() || failed {
                    return;
                }
            }
        })
    }

    /// Runs `produce` on the loader thread inside a decode pool of `cfg.threads`, handing its
    /// batches over a channel of `cfg.prefetch` slots.
    fn spawn(
        cfg: LoaderConfig,
        produce: impl FnOnce(&LoaderConfig, &SyncSender<Result<Batch, TrainError>>) + Send + 'static,
    ) -> Result<Self, TrainError> {
        if cfg.batch_size == 0 {
            return Err(TrainError::Config("batch size must be at least 1".into()));
        }
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(cfg.threads.max(1))
            .thread_name(|i| format!("mcrl-decode-{i}"))
            .build()
            .map_err(|e| TrainError::Config(format!("cannot start the decode pool ({e})")))?;
        let (tx, rx) = sync_channel(cfg.prefetch.max(1));
        let handle = std::thread::Builder::new()
            .name("mcrl-loader".into())
            .spawn(move || pool.install(|| produce(&cfg, &tx)))
            .map_err(TrainError::io(
                "spawn the loader thread for",
                PathBuf::new(),
            ))?;
        Ok(Self {
            rx,
            handle: Some(handle),
        })
    }
}

impl Iterator for Loader {
    type Item = Result<Batch, TrainError>;
    fn next(&mut self) -> Option<Self::Item> {
        self.rx.recv().ok()
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        // Unblock the sender, then wait for it to notice.
        let (_tx, rx) = sync_channel(1);
        drop(std::mem::replace(&mut self.rx, rx));
        if let Some(h) = self.handle.take() {
            let _ = h.join();
        }
    }
}

struct Stop;

/// The loader loop; `emit` returns false when the consumer has gone.
fn run_loader(
    mut files: Vec<TripletFile>,
    cfg: &LoaderConfig,
    emit: &mut dyn FnMut(Batch) -> bool,
) -> Result<(), TrainError> {
    let mut rng = epoch_rng(cfg.seed, cfg.epoch);
    let shuffle = cfg.shuffle_buffer > 1;
    if shuffle {
        files.shuffle(&mut rng);
    }
    let mut buffer: Vec<RawTriplet> = Vec::with_capacity(cfg.shuffle_buffer);
    // This rank's share of the stream: every world-th sample from its rank on, as many as
    // every rank takes.
    let (mut position, mut taken) = (0usize, 0usize);
    let mut mine = move || {
        let keep =
            position % cfg.share.world == cfg.share.rank && cfg.share_len.is_none_or(|n| taken < n);
        position += 1;
        taken += usize::from(keep);
        keep
    };
    let mut pending: Vec<RawTriplet> = Vec::with_capacity(cfg.batch_size);
    let mut flush = |pending: &mut Vec<RawTriplet>| -> Result<Option<Stop>, TrainError> {
        let raw = std::mem::replace(pending, Vec::with_capacity(cfg.batch_size));
        let batch = make_batch(raw, cfg.image_height, cfg.image_width)?;
        Ok(if emit(batch) { None } else { Some(Stop) })
    };
    for file in &files {
        let mut stopped = false;
        let mut row = 0u64;
        let res = read_triplets(&file.path, cfg.batch_size.max(64), |rows| {
            for t in rows {
                let selected = file.rows.as_ref().is_none_or(|r| r.contains(&row));
                row += 1;
                if !selected {
                    continue;
                }
                let out = if shuffle {
                    if buffer.len() < cfg.shuffle_buffer {
                        buffer.push(t);
                        continue;
                    }
                    let i = rng.gen_range(0..buffer.len());
                    std::mem::replace(&mut buffer[i], t)
                } else {
                    t
                };
                if !mine() {
                    continue;
                }
                pending.push(out);
                if pending.len() == cfg.batch_size && flush(&mut pending)?.is_some() {
                    stopped = true;
                    return Err(TrainError::LoaderGone);
                }
            }
            Ok(())
        });
        match res {
            Err(TrainError::LoaderGone) if stopped => return Ok(()),
            Err(TrainError::BadTriplet {
                triplet_id, reason, ..
            }) => {
                return Err(TrainError::BadTriplet {
                    path: file.path.clone(),
                    triplet_id,
                    reason,
                })
            }
            other => other?,
        }
    }
    buffer.shuffle(&mut rng);
    for t in buffer {
        if !mine() {
            continue;
        }
        pending.push(t);
        if pending.len() == cfg.batch_size && flush(&mut pending)?.is_some() {
            return Ok(());
        }
    }
    if !pending.is_empty() && !cfg.drop_last {
        flush(&mut pending)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn epoch_rngs_differ_and_repeat() {
        let a: u64 = epoch_rng(7, 0).gen();
        let b: u64 = epoch_rng(7, 0).gen();
        let c: u64 = epoch_rng(7, 1).gen();
        assert_eq!(a, b);
        assert_ne!(a, c);
    }

    #[test]
    fn shares_are_equal_disjoint_and_cover_the_cut_order() {
        // DistributedSampler(drop_last=True): 10 samples on 3 ranks keep 9, rank r takes
        // positions r, r + 3, r + 6.
        let order: Vec<usize> = vec![7, 3, 9, 0, 5, 1, 8, 2, 6, 4];
        let shares: Vec<Vec<usize>> = (0..3)
            .map(|rank| Share { rank, world: 3 }.of(&order))
            .collect();
        assert_eq!(shares[0], [7, 0, 8]);
        assert_eq!(shares[1], [3, 5, 2]);
        assert_eq!(shares[2], [9, 1, 6]);
        let mut all: Vec<usize> = shares.concat();
        all.sort_unstable();
        let mut kept = order[..9].to_vec();
        kept.sort_unstable();
        assert_eq!(all, kept);
        assert_eq!(Share::WHOLE.of(&order), order);
    }

    #[test]
    fn bad_jpeg_is_reported() {
        let e = decode_image(b"not a jpeg", 28, 112).unwrap_err();
        assert!(e.contains("JPEG"), "{e}");
    }
}
