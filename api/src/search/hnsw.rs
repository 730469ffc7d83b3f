//! Approximate search: an HNSW graph (the `instant-distance` crate: small, pure Rust, its few
//! dependencies are already in our tree) over the rows of a [`Matrix`], distance `1 − cosine`.
//! Points are `(shared row-major buffer, row index)` so the graph holds no copy per point.
//! Filters are applied after the graph search; callers fall back to exact search when too few
//! hits survive or `k` exceeds `ef_search`.

use std::cell::RefCell;
use std::sync::Arc;

use instant_distance::{Builder, Hnsw, Point, Search};

use super::{dot, Hit, Matrix, RowFilter};

/// Build and search parameters.
#[derive(Clone, Copy, Debug)]
pub struct HnswParams {
    pub ef_construction: usize,
    pub ef_search: usize,
    pub seed: u64,
}

impl Default for HnswParams {
    fn default() -> Self {
        Self {
            ef_construction: 100,
            ef_search: 128,
            seed: 0x6d63_726c,
        }
    }
}

#[derive(Clone)]
struct Row {
    data: Arc<[f32]>,
    idx: u32,
    dim: u32,
}

impl Row {
    fn values(&self) -> &[f32] {
        let (d, i) = (self.dim as usize, self.idx as usize);
        &self.data[i * d..(i + 1) * d]
    }
}

impl Point for Row {
    fn distance(&self, other: &Self) -> f32 {
        1.0 - dot(self.values(), other.values())
    }
}

/// An HNSW index over the rows of one matrix.
pub struct HnswIndex {
    graph: Hnsw<Row>,
    dim: usize,
    len: usize,
    params: HnswParams,
}

thread_local! {
    static SEARCH: RefCell<Search> = RefCell::new(Search::default());
}

impl HnswIndex {
    /// Builds the graph (parallel over rayon's pool).
    pub fn build(m: &Matrix, params: HnswParams) -> Self {
        let dim = m.dim();
        let data: Arc<[f32]> = m.to_rows().into();
        let points: Vec<Row> = (0..m.len() as u32)
            .map(|idx| Row {
                data: data.clone(),
                idx,
                dim: dim as u32,
            })
            .collect();
        let (graph, _) = Builder::default()
            .ef_construction(params.ef_construction)
            .ef_search(params.ef_search)
            .seed(params.seed)
            .build_hnsw(points);
        Self {
            graph,
            dim,
            len: m.len(),
            params,
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn params(&self) -> HnswParams {
        self.params
    }

    /// Up to `k` approximate nearest rows that pass `filter`, best first. May return fewer
    /// than `k` (at most `ef_search` candidates are examined).
    pub fn search(&self, query: &[f32], k: usize, filter: RowFilter<'_>) -> Vec<Hit> {
        assert_eq!(query.len(), self.dim, "query has the wrong dimension");
        let q = Row {
            data: query.into(),
            idx: 0,
            dim: self.dim as u32,
        };
        SEARCH.with(|s| {
            let mut s = s.borrow_mut();
            self.graph
                .search(&q, &mut s)
                .map(|item| Hit {
                    index: item.point.idx,
                    score: 1.0 - item.distance,
                })
                .filter(|h| filter.is_none_or(|f| f[h.index as usize]))
                .take(k)
                .collect()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::random_unit;
    use super::super::top_k;
    use super::*;

    #[test]
    fn hnsw_recall_is_high_on_a_small_set() {
        let dim = 16;
        let rows = random_unit(1500, dim, 11);
        let m = Matrix::from_rows(&rows, dim);
        let idx = HnswIndex::build(&m, HnswParams::default());
        let mut found = 0;
        let queries = random_unit(20, dim, 12);
        for q in queries.chunks(dim) {
            let exact = top_k(&m, q, 10, None);
            let approx = idx.search(q, 10, None);
            found += approx
                .iter()
                .filter(|h| exact.iter().any(|e| e.index == h.index))
                .count();
        }
        assert!(found >= 180, "recall@10 too low: {found}/200");
        // A stored row finds itself first.
        let hit = idx.search(&rows[dim * 7..dim * 8], 1, None);
        assert_eq!(hit[0].index, 7);
    }
}
