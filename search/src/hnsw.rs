//! Approximate search: an HNSW graph (the `hnsw_rs` crate: maintained, parallel insertion,
//! filtered search) over the rows of a [`Matrix`], distance `1 − cosine` computed by our SIMD
//! dot product. Filters are applied inside the graph search; callers fall back to exact search
//! when too few hits survive or `k` exceeds `ef_search`.

use hnsw_rs::anndists::dist::Distance;
use hnsw_rs::hnsw::Hnsw;

use super::{dot, Hit, Matrix, RowFilter};

/// Build and search parameters.
#[derive(Clone, Copy, Debug)]
pub struct HnswParams {
    /// Links per node (layer 0 keeps twice as many).
    pub m: usize,
    pub ef_construction: usize,
    pub ef_search: usize,
}

impl Default for HnswParams {
    fn default() -> Self {
        Self {
            m: 16,
            ef_construction: 100,
            ef_search: 128,
        }
    }
}

/// `1 − a·b` on unit vectors.
#[derive(Clone, Copy, Default)]
pub struct CosineDot;

impl Distance<f32> for CosineDot {
    fn eval(&self, a: &[f32], b: &[f32]) -> f32 {
        (1.0 - dot(a, b)).max(0.0)
    }
}

/// An HNSW index over the rows of one matrix.
pub struct HnswIndex {
    graph: Hnsw<'static, f32, CosineDot>,
    dim: usize,
    len: usize,
    params: HnswParams,
}

impl HnswIndex {
    /// Builds the graph (parallel over rayon's pool).
    pub fn build(m: &Matrix, params: HnswParams) -> Self {
        let dim = m.dim();
        let rows = m.to_rows();
        let max_layer = 16;
        let mut graph = Hnsw::new(
            params.m,
            m.len().max(1),
            max_layer,
            params.ef_construction,
            CosineDot,
        );
        let items: Vec<(&[f32], usize)> = rows.chunks(dim).zip(0..).collect();
        graph.parallel_insert_slice(&items);
        graph.set_searching_mode(true);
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

    /// Up to `k` approximate nearest rows that pass `filter`, best first.
    pub fn search(&self, query: &[f32], k: usize, filter: RowFilter<'_>) -> Vec<Hit> {
        assert_eq!(query.len(), self.dim, "query has the wrong dimension");
        if self.len == 0 || k == 0 {
            return Vec::new();
        }
        let ef = self.params.ef_search.max(k);
        let found = match filter {
            None => self.graph.search(query, k, ef),
            Some(mask) => {
                let f = |id: &usize| mask.get(*id).copied().unwrap_or(false);
                self.graph.search_filter(query, k, ef, Some(&f))
            }
        };
        let mut hits: Vec<Hit> = found
            .into_iter()
            .map(|n| Hit {
                index: n.d_id as u32,
                score: 1.0 - n.distance,
            })
            .collect();
        hits.sort_by(super::better);
        hits.truncate(k);
        hits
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
