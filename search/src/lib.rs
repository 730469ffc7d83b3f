//! Nearest-neighbour search over L2-normalised embeddings: cosine similarity is the inner
//! product. [`Matrix`] holds the vectors contiguously in 16-row panels (dimension-major inside a
//! panel) so that the exact scan is a register-blocked FMA kernel with no horizontal sums;
//! [`top_k`] and [`top_k_batch`] split the panels across rayon threads when no other scan is
//! running (see [`ACTIVE_SCANS`]) and keep a small heap per query. [`HnswIndex`] is the
//! approximate alternative for large stores.
//!
//! `mcrl serve` (the `mcrl-api` crate) is the only user. These loops are a crate of their own
//! so that they build at opt-level 3 while the HTTP handlers and SQL gate around them build at
//! a lower level, which is most of what a release build of the server costs (Cargo.toml).

mod hnsw;
mod kernel;

use std::cmp::Ordering;
use std::sync::atomic::{self, AtomicUsize};

use rayon::prelude::*;

pub use hnsw::{HnswIndex, HnswParams};

/// Rows per panel of a [`Matrix`].
pub const PANEL: usize = 16;

/// Rows per unit of parallel work (fits in L2 at 128-d: 2048 · 128 · 4 B = 1 MiB).
const CHUNK_ROWS: usize = 2048;

/// Below this many rows a search stays on the calling thread.
const PARALLEL_MIN_ROWS: usize = 16_384;

/// Exact scans running now, in this process. A scan that starts while another runs stays on its
/// own (blocking) thread instead of splitting over the shared rayon pool: with concurrent
/// queries the cores are busy anyway, and on the pool a later query's chunks can overtake an
/// earlier one's. `benches/api/http_bench.rs` at 100k rows, 8 connections, 2 cores: p99
/// 189–224 ms with every scan on the pool, 59 ms with every scan serial, at the same
/// 230–245 requests/s.
static ACTIVE_SCANS: AtomicUsize = AtomicUsize::new(0);

/// Counts one scan in [`ACTIVE_SCANS`] while it lives.
struct ActiveScan {
    alone: bool,
}

impl ActiveScan {
    fn enter() -> Self {
        let before = ACTIVE_SCANS.fetch_add(1, atomic::Ordering::AcqRel);
        Self { alone: before == 0 }
    }
}

impl Drop for ActiveScan {
    fn drop(&mut self) {
        ACTIVE_SCANS.fetch_sub(1, atomic::Ordering::AcqRel);
    }
}

/// A dense `n × dim` f32 matrix stored in panels of [`PANEL`] rows: element `(r, d)` lives at
/// `panels[(r / PANEL) · PANEL · dim + d · PANEL + r % PANEL]`. Padding rows are zero.
#[derive(Clone, Debug)]
pub struct Matrix {
    n: usize,
    dim: usize,
    panels: Vec<f32>,
}

impl Matrix {
    /// Packs row-major data (`rows.len() == n · dim`).
    pub fn from_rows(rows: &[f32], dim: usize) -> Self {
        assert!(
            dim > 0 && rows.len().checked_rem(dim) == Some(0),
            "rows must be n · dim"
        );
        let n = rows.len() / dim;
        let n_panels = n.div_ceil(PANEL);
        let mut panels = vec![0f32; n_panels * PANEL * dim];
        panels
            .par_chunks_mut(PANEL * dim)
            .enumerate()
            .for_each(|(p, panel)| {
                for lane in 0..PANEL {
                    let r = p * PANEL + lane;
                    if r >= n {
                        break;
                    }
                    let row = &rows[r * dim..(r + 1) * dim];
                    for (d, v) in row.iter().enumerate() {
                        panel[d * PANEL + lane] = *v;
                    }
                }
            });
        Self { n, dim, panels }
    }

    pub fn len(&self) -> usize {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Bytes held by the packed data.
    pub fn size_bytes(&self) -> usize {
        self.panels.len() * std::mem::size_of::<f32>()
    }

    /// Copies row `i` out of the panels.
    pub fn row(&self, i: usize) -> Vec<f32> {
        let base = (i / PANEL) * PANEL * self.dim;
        let lane = i % PANEL;
        (0..self.dim)
            .map(|d| self.panels[base + d * PANEL + lane])
            .collect()
    }

    /// All rows, row-major.
    pub fn to_rows(&self) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.n * self.dim);
        for i in 0..self.n {
            out.extend(self.row(i));
        }
        out
    }
}

/// One search result: the row index in the matrix and its inner product with the query.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    pub index: u32,
    pub score: f32,
}

/// Best first: higher score, then lower index (so results are deterministic under ties).
fn better(a: &Hit, b: &Hit) -> Ordering {
    b.score
        .partial_cmp(&a.score)
        .unwrap_or(Ordering::Equal)
        .then(a.index.cmp(&b.index))
}

/// A bounded min-heap of the best `k` hits seen so far.
#[derive(Clone, Debug)]
pub(crate) struct TopK {
    k: usize,
    /// Min-heap on (score, then reversed index): `heap[0]` is the worst kept hit.
    heap: Vec<Hit>,
}

impl TopK {
    pub(crate) fn new(k: usize) -> Self {
        Self {
            k,
            heap: Vec::with_capacity(k.min(4096)),
        }
    }

    /// Scores must beat this to be considered.
    #[inline]
    pub(crate) fn threshold(&self) -> f32 {
        if self.k == 0 {
            f32::INFINITY
        } else if self.heap.len() < self.k {
            f32::NEG_INFINITY
        } else {
            self.heap[0].score
        }
    }

    /// `worse(a, b)`: a ranks below b.
    #[inline]
    fn worse(a: &Hit, b: &Hit) -> bool {
        a.score < b.score || (a.score == b.score && a.index > b.index)
    }

    /// Offers a hit; callers scan rows in ascending order, so a tie with the threshold loses.
    #[inline]
    pub(crate) fn push(&mut self, hit: Hit) {
        if self.k == 0 || hit.score.is_nan() {
            return;
        }
        if self.heap.len() < self.k {
            self.heap.push(hit);
            let mut i = self.heap.len() - 1;
            while i > 0 {
                let parent = (i - 1) / 2;
                if Self::worse(&self.heap[i], &self.heap[parent]) {
                    self.heap.swap(i, parent);
                    i = parent;
                } else {
                    break;
                }
            }
        } else if Self::worse(&self.heap[0], &hit) {
            self.heap[0] = hit;
            let n = self.heap.len();
            let mut i = 0;
            loop {
                let (l, r) = (2 * i + 1, 2 * i + 2);
                let mut m = i;
                if l < n && Self::worse(&self.heap[l], &self.heap[m]) {
                    m = l;
                }
                if r < n && Self::worse(&self.heap[r], &self.heap[m]) {
                    m = r;
                }
                if m == i {
                    break;
                }
                self.heap.swap(i, m);
                i = m;
            }
        }
    }

    pub(crate) fn merge(mut self, other: TopK) -> TopK {
        for h in other.heap {
            self.push(h);
        }
        self
    }

    pub(crate) fn into_sorted(mut self) -> Vec<Hit> {
        self.heap.sort_by(better);
        self.heap
    }
}

/// Which rows may be returned (`None`: all).
pub type RowFilter<'a> = Option<&'a [bool]>;

/// Exact top-`k` rows of `m` by inner product with `query` (`query.len() == m.dim()`), best
/// first. Rows where `filter` is false are skipped.
pub fn top_k(m: &Matrix, query: &[f32], k: usize, filter: RowFilter<'_>) -> Vec<Hit> {
    top_k_batch(m, query, k, filter)
        .into_iter()
        .next()
        .unwrap_or_default()
}

/// Exact top-`k` for each of `queries.len() / m.dim()` row-major queries, in one pass over the
/// matrix (each chunk of rows is scored against every query while it is in cache).
pub fn top_k_batch(m: &Matrix, queries: &[f32], k: usize, filter: RowFilter<'_>) -> Vec<Vec<Hit>> {
    assert_eq!(queries.len() % m.dim, 0, "queries must be nq · dim");
    let nq = queries.len() / m.dim;
    if nq == 0 {
        return Vec::new();
    }
    if let Some(f) = filter {
        assert_eq!(f.len(), m.n, "filter must have one entry per row");
    }
    let k = k.min(m.n);
    let n_panels = m.n.div_ceil(PANEL);
    let chunk_panels = CHUNK_ROWS / PANEL;
    let scan = |first_panel: usize, last_panel: usize, tops: &mut [TopK]| {
        kernel::scan(
            &m.panels,
            m.dim,
            m.n,
            first_panel..last_panel,
            queries,
            tops,
            filter,
        )
    };
    let active = ActiveScan::enter();
    let tops = if m.n < PARALLEL_MIN_ROWS || rayon::current_num_threads() == 1 || !active.alone {
        let mut tops = vec![TopK::new(k); nq];
        let mut p = 0;
        while p < n_panels {
            let end = (p + chunk_panels).min(n_panels);
            scan(p, end, &mut tops);
            p = end;
        }
        tops
    } else {
        let n_chunks = n_panels.div_ceil(chunk_panels);
        (0..n_chunks)
            .into_par_iter()
            .fold(
                || vec![TopK::new(k); nq],
                |mut tops, c| {
                    let p = c * chunk_panels;
                    scan(p, (p + chunk_panels).min(n_panels), &mut tops);
                    tops
                },
            )
            .reduce(
                || vec![TopK::new(k); nq],
                |a, b| a.into_iter().zip(b).map(|(x, y)| x.merge(y)).collect(),
            )
    };
    tops.into_iter().map(TopK::into_sorted).collect()
}

/// Inner product (SIMD where the CPU has it).
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    kernel::dot(a, b)
}

/// Scales `v` to unit L2 norm; returns false (leaving `v` alone) when its norm is zero or not
/// finite.
pub fn normalize(v: &mut [f32]) -> bool {
    let norm = v
        .iter()
        .map(|x| (*x as f64) * (*x as f64))
        .sum::<f64>()
        .sqrt();
    if !norm.is_finite() || norm == 0.0 {
        return false;
    }
    let inv = (1.0 / norm) as f32;
    v.iter_mut().for_each(|x| *x *= inv);
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small deterministic generator (splitmix64) so tests need no rand crate.
    pub(crate) fn random_unit(n: usize, dim: usize, seed: u64) -> Vec<f32> {
        let mut s = seed;
        let mut next = || {
            s = s.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = s;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        };
        let mut out: Vec<f32> = (0..n * dim).map(|_| next()).collect();
        out.chunks_mut(dim).for_each(|r| {
            normalize(r);
        });
        out
    }

    fn naive(rows: &[f32], dim: usize, q: &[f32], k: usize, filter: RowFilter<'_>) -> Vec<Hit> {
        let mut hits: Vec<Hit> = rows
            .chunks(dim)
            .enumerate()
            .filter(|(i, _)| filter.is_none_or(|f| f[*i]))
            .map(|(i, r)| Hit {
                index: i as u32,
                score: r.iter().zip(q).map(|(a, b)| a * b).sum(),
            })
            .collect();
        hits.sort_by(better);
        hits.truncate(k);
        hits
    }

    fn same(a: &[Hit], b: &[Hit]) {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert!((x.score - y.score).abs() < 1e-4, "{x:?} vs {y:?}");
        }
        // Index sets agree except possibly for near-ties at the boundary.
        let common = a
            .iter()
            .filter(|h| b.iter().any(|g| g.index == h.index))
            .count();
        assert!(common + 1 >= a.len());
    }

    #[test]
    fn packs_and_unpacks_rows() {
        let rows = random_unit(37, 5, 1);
        let m = Matrix::from_rows(&rows, 5);
        assert_eq!(m.len(), 37);
        assert_eq!(m.to_rows(), rows);
        assert_eq!(m.row(20), rows[100..105].to_vec());
    }

    #[test]
    fn a_scan_beside_another_stays_serial_and_finds_the_same_rows() {
        let (n, dim) = (3 * PARALLEL_MIN_ROWS, 16);
        let rows = random_unit(n, dim, 5);
        let m = Matrix::from_rows(&rows, dim);
        let q = random_unit(1, dim, 6);
        let want = naive(&rows, dim, &q, 10, None);
        let other = ActiveScan::enter();
        assert!(
            !ActiveScan::enter().alone,
            "a second scan must see the first"
        );
        same(&top_k(&m, &q, 10, None), &want);
        drop(other);
        same(&top_k(&m, &q, 10, None), &want);
    }

    #[test]
    fn exact_matches_naive_for_all_batch_sizes() {
        for &(n, dim) in &[(1usize, 8usize), (15, 3), (100, 128), (20_000, 16)] {
            let rows = random_unit(n, dim, n as u64);
            let m = Matrix::from_rows(&rows, dim);
            for nq in [1usize, 2, 3, 4, 5, 6, 7, 13] {
                let qs = random_unit(nq, dim, 99 + nq as u64);
                let got = top_k_batch(&m, &qs, 10, None);
                assert_eq!(got.len(), nq);
                for (qi, g) in got.iter().enumerate() {
                    let want = naive(&rows, dim, &qs[qi * dim..(qi + 1) * dim], 10, None);
                    same(g, &want);
                }
            }
        }
    }

    #[test]
    fn filter_and_k_bounds() {
        let rows = random_unit(500, 16, 3);
        let m = Matrix::from_rows(&rows, 16);
        let filter: Vec<bool> = (0..500).map(|i| i % 7 == 0).collect();
        let q = &rows[16 * 14..16 * 15];
        let got = top_k(&m, q, 5, Some(&filter));
        assert_eq!(got[0].index, 14);
        assert!(got.iter().all(|h| h.index % 7 == 0));
        same(&got, &naive(&rows, 16, q, 5, Some(&filter)));
        assert_eq!(top_k(&m, q, 10_000, None).len(), 500);
        assert!(top_k(&m, q, 0, None).is_empty());
    }

    #[test]
    fn ties_are_broken_by_index() {
        let rows = vec![1.0f32; 4 * 40];
        let m = Matrix::from_rows(&rows, 4);
        let got = top_k(&m, &[0.5; 4], 3, None);
        assert_eq!(
            got.iter().map(|h| h.index).collect::<Vec<_>>(),
            vec![0, 1, 2]
        );
    }

    #[test]
    fn normalize_rejects_zero() {
        let mut z = vec![0.0f32; 4];
        assert!(!normalize(&mut z));
        let mut v = vec![3.0f32, 4.0];
        assert!(normalize(&mut v));
        assert!((v[0] - 0.6).abs() < 1e-6);
    }
}
