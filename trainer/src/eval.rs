//! Cross-modal retrieval (paper §4.2, Table 1; SPEC §7) computed from the stored embeddings:
//! S = locomotion · sceneᵀ over the N triplets of a split; locomotion → scene ranks the row of
//! each query, scene → locomotion (the paper's "o&a → s") its column; rank-k accuracy is the
//! share of queries whose own triplet is among the k best. Ties are counted against the query
//! (a collapsed model that maps everything to one point scores 0, not 100 %). The random
//! baseline is k/N.

use std::fmt;
use std::path::Path;

use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use mcrl_schemas::channels::EMBED_DIM;

use crate::checkpoint::model_dir;
use crate::embed::read_embeddings;
use crate::error::TrainError;
use crate::selection::select_triplets;

pub const RANKS: [usize; 4] = [1, 5, 10, 50];

/// Rank-k accuracies (fractions in [0, 1], one per `ks`) of both directions.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DirectionScores {
    pub locomotion_to_scene: Vec<f64>,
    pub scene_to_locomotion: Vec<f64>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BaselineScores {
    pub model_id: String,
    #[serde(flatten)]
    pub scores: DirectionScores,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RetrievalReport {
    pub model_id: String,
    pub split: String,
    pub n: usize,
    pub ks: Vec<usize>,
    #[serde(flatten)]
    pub scores: DirectionScores,
    /// k/N per k.
    pub random: Vec<f64>,
    /// The "mask a" model, when given.
    pub baseline: Option<BaselineScores>,
}

/// 0-based rank of each query's own item, both directions, from row-major (N, D) embeddings.
pub fn retrieval_ranks(
    loc: &[f32],
    scene: &[f32],
    dim: usize,
) -> Result<(Vec<usize>, Vec<usize>), TrainError> {
    let n = loc.len() / dim.max(1);
    if loc.len() != n * dim || scene.len() != loc.len() {
        return Err(TrainError::Input(format!(
            "{} locomotion and {} scene values do not form two N×{dim} matrices",
            loc.len(),
            scene.len()
        )));
    }
    if n == 0 {
        return Ok((Vec::new(), Vec::new()));
    }
    let l = Tensor::from_slice(loc).view([n as i64, dim as i64]);
    let s = Tensor::from_slice(scene).view([n as i64, dim as i64]);
    Ok((ranks_of(&l, &s)?, ranks_of(&s, &l)?))
}

/// For each row i of `q`, the number of rows j ≠ i of `k` with q_i·k_j ≥ q_i·k_i.
fn ranks_of(q: &Tensor, k: &Tensor) -> Result<Vec<usize>, TrainError> {
    let n = q.size()[0];
    let block = 1024;
    let mut out = Vec::with_capacity(n as usize);
    let kt = k.tr();
    let mut start = 0;
    while start < n {
        let len = block.min(n - start);
        let sims = q.narrow(0, start, len).matmul(&kt);
        let own = Tensor::arange_start(start, start + len, (Kind::Int64, Device::Cpu)).unsqueeze(1);
        let diag = sims.gather(1, &own, false);
        let ge = sims.ge_tensor(&diag).sum_dim_intlist(1, false, Kind::Int64) - 1;
        let ranks = Vec::<i64>::try_from(&ge).map_err(TrainError::torch("reading ranks"))?;
        out.extend(ranks.into_iter().map(|r| r.max(0) as usize));
        start += len;
    }
    Ok(out)
}

/// Share of ranks below each k.
pub fn rank_accuracy(ranks: &[usize], ks: &[usize]) -> Vec<f64> {
    let n = ranks.len().max(1) as f64;
    ks.iter()
        .map(|&k| ranks.iter().filter(|&&r| r < k).count() as f64 / n)
        .collect()
}

/// Triplet ids of a selector (`selection`): a split, or `<split>:test` of the reference split.
fn split_ids(store: &Path, split: &str) -> Result<Vec<String>, TrainError> {
    let mut ids = Vec::new();
    for f in select_triplets(store, &[split.to_string()])? {
        let all = mcrl_store::read_triplet_ids(&f.path)?;
        match &f.rows {
            Some(r) => ids.extend(
                all.into_iter()
                    .skip(r.start as usize)
                    .take(r.end.saturating_sub(r.start) as usize),
            ),
            None => ids.extend(all),
        }
    }
    Ok(ids)
}

/// Scores of one model on the given triplet ids.
fn score_model(
    store: &Path,
    model_id: &str,
    split: &str,
    ids: &[String],
) -> Result<DirectionScores, TrainError> {
    let emb = read_embeddings(store, model_id)?;
    let mut loc = Vec::with_capacity(ids.len() * EMBED_DIM);
    let mut scene = Vec::with_capacity(ids.len() * EMBED_DIM);
    let mut missing = Vec::new();
    for id in ids {
        match emb.index.get(id) {
            Some(&i) => {
                loc.extend_from_slice(&emb.locomotion[i * EMBED_DIM..(i + 1) * EMBED_DIM]);
                scene.extend_from_slice(&emb.scene[i * EMBED_DIM..(i + 1) * EMBED_DIM]);
            }
            None => missing.push(id.clone()),
        }
    }
    if let Some(first) = missing.first() {
        return Err(TrainError::MissingEmbeddings {
            model_id: model_id.to_string(),
            split: split.to_string(),
            missing: missing.len(),
            total: ids.len(),
            first: first.clone(),
        });
    }
    let (l2s, s2l) = retrieval_ranks(&loc, &scene, EMBED_DIM)?;
    Ok(DirectionScores {
        locomotion_to_scene: rank_accuracy(&l2s, &RANKS),
        scene_to_locomotion: rank_accuracy(&s2l, &RANKS),
    })
}

/// Retrieval on `split` (SPEC: `test`; `table1:test` for the reference split of Table 1) for
/// `model_id` and optionally a "mask a" baseline; also written to
/// `models/<id>/retrieval-<split>.json` (`:` as `-`) when the model folder exists.
pub fn eval_retrieval(
    store: &Path,
    model_id: &str,
    baseline: Option<&str>,
    split: &str,
) -> Result<RetrievalReport, TrainError> {
    let ids = split_ids(store, split)?;
    if ids.is_empty() {
        return Err(TrainError::NoTriplets {
            root: store.to_path_buf(),
            splits: vec![split.to_string()],
        });
    }
    let scores = score_model(store, model_id, split, &ids)?;
    let baseline = match baseline {
        Some(b) => Some(BaselineScores {
            model_id: b.to_string(),
            scores: score_model(store, b, split, &ids)?,
        }),
        None => None,
    };
    let n = ids.len();
    let report = RetrievalReport {
        model_id: model_id.to_string(),
        split: split.to_string(),
        n,
        ks: RANKS.to_vec(),
        scores,
        random: RANKS
            .iter()
            .map(|&k| (k.min(n)) as f64 / n as f64)
            .collect(),
        baseline,
    };
    let folder = mcrl_store::ModelDir::at(model_dir(store, model_id));
    if folder.dir().is_dir() {
        let name = split.replace(':', "-");
        folder.write_json(&format!("retrieval-{name}.json"), &report)?;
    }
    Ok(report)
}

impl fmt::Display for RetrievalReport {
    /// The paper's Table 1 layout, with rank-5 added.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "Retrieval rank-n accuracy, split={} (N={}), model={}",
            self.split, self.n, self.model_id
        )?;
        write!(f, "{:<10} {:<24}", "task", "method")?;
        for k in &self.ks {
            write!(f, " {:>9}", format!("rank-{k}"))?;
        }
        writeln!(f)?;
        let line = |f: &mut fmt::Formatter<'_>, task: &str, method: &str, v: &[f64]| {
            write!(f, "{task:<10} {method:<24}")?;
            for x in v {
                write!(f, " {:>8.2}%", 100.0 * x)?;
            }
            writeln!(f)
        };
        let rule = "-".repeat(35 + 10 * self.ks.len());
        writeln!(f, "{rule}")?;
        line(f, "o&a -> s", "rand.", &self.random)?;
        if let Some(b) = &self.baseline {
            line(
                f,
                "o&a -> s",
                &format!("mask a ({})", b.model_id),
                &b.scores.scene_to_locomotion,
            )?;
        }
        line(f, "o&a -> s", "ours", &self.scores.scene_to_locomotion)?;
        writeln!(f, "{rule}")?;
        line(f, "s -> o&a", "rand.", &self.random)?;
        if let Some(b) = &self.baseline {
            line(
                f,
                "s -> o&a",
                &format!("mask a ({})", b.model_id),
                &b.scores.locomotion_to_scene,
            )?;
        }
        line(f, "s -> o&a", "ours", &self.scores.locomotion_to_scene)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit(dim: usize, i: usize) -> Vec<f32> {
        let mut v = vec![0f32; dim];
        v[i] = 1.0;
        v
    }

    #[test]
    fn ranks_by_hand() {
        // 3 items in 2-d. loc: e0, e1, e1; scene: e0, e1, (e0+e1)/√2·… chosen so that
        // S = [[1, 0, .6], [0, 1, .8], [0, 1, .8]].
        let loc: Vec<f32> = [unit(2, 0), unit(2, 1), unit(2, 1)].concat();
        let scene: Vec<f32> = [unit(2, 0), unit(2, 1), vec![0.6, 0.8]].concat();
        let (l2s, s2l) = retrieval_ranks(&loc, &scene, 2).expect("ranks");
        // row 0: own 1 is best → 0; row 1: own 1 is best → 0; row 2: own .8 < 1 → 1.
        assert_eq!(l2s, vec![0, 0, 1]);
        // column 0: [1, 0, 0] → 0; column 1: [0, 1, 1], own (row 1) = 1 ties row 2 → 1;
        // column 2: [.6, .8, .8], own (row 2) .8 ties row 1 → 1.
        assert_eq!(s2l, vec![0, 1, 1]);
        assert_eq!(rank_accuracy(&l2s, &[1, 2]), vec![2.0 / 3.0, 1.0]);
        assert_eq!(rank_accuracy(&s2l, &[1, 2]), vec![1.0 / 3.0, 1.0]);
    }

    #[test]
    fn collapsed_embeddings_score_zero() {
        let v: Vec<f32> = (0..10).flat_map(|_| unit(4, 0)).collect();
        let (a, b) = retrieval_ranks(&v, &v, 4).expect("ranks");
        assert!(a.iter().chain(&b).all(|&r| r == 9));
    }

    #[test]
    fn table_prints_like_the_paper() {
        let r = RetrievalReport {
            model_id: "m".into(),
            split: "test".into(),
            n: 100,
            ks: RANKS.to_vec(),
            scores: DirectionScores {
                locomotion_to_scene: vec![0.1, 0.2, 0.3, 0.9],
                scene_to_locomotion: vec![0.1, 0.2, 0.3, 0.9],
            },
            random: vec![0.01, 0.05, 0.1, 0.5],
            baseline: None,
        };
        let s = r.to_string();
        assert!(s.contains("o&a -> s"), "{s}");
        assert!(s.contains("rank-50"));
        assert!(s.contains("90.00%"));
        let j = serde_json::to_value(&r).unwrap_or_default();
        assert_eq!(j["scene_to_locomotion"][3], 0.9);
    }
}
