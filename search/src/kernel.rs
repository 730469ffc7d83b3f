//! The exact-scan kernel: scores a range of 16-row panels against groups of up to six queries
//! at once (`Q` queries × `S` partial sums over the dimension × 2 vectors of 8 lanes stay in
//! registers), then offers only the lanes that beat each query's current top-k threshold.
//! AVX-512F on x86-64 when the CPU has it (one 16-lane register per panel column), else
//! AVX2+FMA (two 8-lane registers), else portable code (checked at run time); each is tested
//! against the others and a naive scan.

use std::ops::Range;

use super::{Hit, RowFilter, TopK, PANEL};

/// Scores panels `panel_range` of `panels` (see [`super::Matrix`]) against every query in
/// `queries` (row-major, `tops.len()` of them) and updates `tops`.
pub(super) fn scan(
    panels: &[f32],
    dim: usize,
    n: usize,
    panel_range: Range<usize>,
    queries: &[f32],
    tops: &mut [TopK],
    filter: RowFilter<'_>,
) {
    assert!(panel_range.end * PANEL * dim <= panels.len());
    assert_eq!(queries.len(), tops.len() * dim);
    let ctx = Ctx {
        panels,
        dim,
        n,
        filter,
    };
    let mut q0 = 0;
    while q0 < tops.len() {
        let rest = tops.len() - q0;
        let take = rest.min(6);
        let qs = &queries[q0 * dim..(q0 + take) * dim];
        let ts = &mut tops[q0..q0 + take];
        let r = panel_range.clone();
        match take {
            6 => ctx.group::<6, 1>(r, qs, ts),
            5 => ctx.group::<5, 1>(r, qs, ts),
            4 => ctx.group::<4, 1>(r, qs, ts),
            3 => ctx.group::<3, 2>(r, qs, ts),
            2 => ctx.group::<2, 2>(r, qs, ts),
            _ => ctx.group::<1, 4>(r, qs, ts),
        }
        q0 += take;
    }
}

struct Ctx<'a> {
    panels: &'a [f32],
    dim: usize,
    n: usize,
    filter: RowFilter<'a>,
}

impl Ctx<'_> {
    fn group<const Q: usize, const S: usize>(
        &self,
        range: Range<usize>,
        qs: &[f32],
        tops: &mut [TopK],
    ) {
        #[cfg(target_arch = "x86_64")]
        {
            if has_avx512() {
                // SAFETY: the CPU supports AVX-512F (checked above); bounds as for AVX2 below.
                unsafe { x86::group512::<Q, S>(self, range, qs, tops) };
                return;
            }
            if has_avx2() {
                // SAFETY: the CPU supports AVX2 and FMA (checked above); bounds are asserted in
                // `scan` and every pointer offset below stays inside those slices.
                unsafe { x86::group::<Q, S>(self, range, qs, tops) };
                return;
            }
        }
        self.group_portable::<Q, S>(range, qs, tops)
    }

    fn group_portable<const Q: usize, const S: usize>(
        &self,
        range: Range<usize>,
        qs: &[f32],
        tops: &mut [TopK],
    ) {
        let dim = self.dim;
        for p in range {
            let panel = &self.panels[p * PANEL * dim..(p + 1) * PANEL * dim];
            let mut acc = [[0f32; PANEL]; Q];
            for d in 0..dim {
                let col = &panel[d * PANEL..(d + 1) * PANEL];
                for q in 0..Q {
                    let b = qs[q * dim + d];
                    for (a, c) in acc[q].iter_mut().zip(col) {
                        *a += c * b;
                    }
                }
            }
            for q in 0..Q {
                self.offer(p, &acc[q], &mut tops[q]);
            }
        }
    }

    /// Offers the lanes of panel `p` that beat the threshold.
    #[inline]
    fn offer(&self, p: usize, scores: &[f32; PANEL], top: &mut TopK) {
        for (lane, &s) in scores.iter().enumerate() {
            if s > top.threshold() {
                let row = p * PANEL + lane;
                if row < self.n && self.filter.is_none_or(|f| f[row]) {
                    top.push(Hit {
                        index: row as u32,
                        score: s,
                    });
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
fn has_avx2() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

#[cfg(target_arch = "x86_64")]
fn has_avx512() -> bool {
    std::arch::is_x86_feature_detected!("avx512f")
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;
    use std::ops::Range;

    use super::{Ctx, TopK, PANEL};

    // Index loops over the register tile read more clearly than zipped iterators here.
    #[allow(clippy::needless_range_loop)]
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn group<const Q: usize, const S: usize>(
        ctx: &Ctx<'_>,
        range: Range<usize>,
        qs: &[f32],
        tops: &mut [TopK],
    ) {
        let dim = ctx.dim;
        let qp = qs.as_ptr();
        for p in range {
            let base = ctx.panels.as_ptr().add(p * PANEL * dim);
            let mut acc = [[[_mm256_setzero_ps(); 2]; S]; Q];
            let mut d = 0;
            while d + S <= dim {
                for s in 0..S {
                    let col = base.add((d + s) * PANEL);
                    let lo = _mm256_loadu_ps(col);
                    let hi = _mm256_loadu_ps(col.add(8));
                    for q in 0..Q {
                        let b = _mm256_broadcast_ss(&*qp.add(q * dim + d + s));
                        acc[q][s][0] = _mm256_fmadd_ps(lo, b, acc[q][s][0]);
                        acc[q][s][1] = _mm256_fmadd_ps(hi, b, acc[q][s][1]);
                    }
                }
                d += S;
            }
            while d < dim {
                let col = base.add(d * PANEL);
                let lo = _mm256_loadu_ps(col);
                let hi = _mm256_loadu_ps(col.add(8));
                for q in 0..Q {
                    let b = _mm256_broadcast_ss(&*qp.add(q * dim + d));
                    acc[q][0][0] = _mm256_fmadd_ps(lo, b, acc[q][0][0]);
                    acc[q][0][1] = _mm256_fmadd_ps(hi, b, acc[q][0][1]);
                }
                d += 1;
            }
            for q in 0..Q {
                let mut lo = acc[q][0][0];
                let mut hi = acc[q][0][1];
                for part in acc[q].iter().skip(1) {
                    lo = _mm256_add_ps(lo, part[0]);
                    hi = _mm256_add_ps(hi, part[1]);
                }
                let top = &mut tops[q];
                let thr = _mm256_set1_ps(top.threshold());
                let mask = _mm256_movemask_ps(_mm256_cmp_ps::<_CMP_GT_OQ>(lo, thr))
                    | (_mm256_movemask_ps(_mm256_cmp_ps::<_CMP_GT_OQ>(hi, thr)) << 8);
                if mask != 0 {
                    let mut scores = [0f32; PANEL];
                    _mm256_storeu_ps(scores.as_mut_ptr(), lo);
                    _mm256_storeu_ps(scores.as_mut_ptr().add(8), hi);
                    ctx.offer(p, &scores, top);
                }
            }
        }
    }

    /// [`group`] with one 512-bit register per panel column: half the FMAs, and FAISS's
    /// BLAS uses the same width where the CPU has it.
    #[allow(clippy::needless_range_loop)]
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn group512<const Q: usize, const S: usize>(
        ctx: &Ctx<'_>,
        range: Range<usize>,
        qs: &[f32],
        tops: &mut [TopK],
    ) {
        let dim = ctx.dim;
        let qp = qs.as_ptr();
        for p in range {
            let base = ctx.panels.as_ptr().add(p * PANEL * dim);
            let mut acc = [[_mm512_setzero_ps(); S]; Q];
            let mut d = 0;
            while d + S <= dim {
                for s in 0..S {
                    let col = _mm512_loadu_ps(base.add((d + s) * PANEL));
                    for q in 0..Q {
                        let b = _mm512_set1_ps(*qp.add(q * dim + d + s));
                        acc[q][s] = _mm512_fmadd_ps(col, b, acc[q][s]);
                    }
                }
                d += S;
            }
            while d < dim {
                let col = _mm512_loadu_ps(base.add(d * PANEL));
                for q in 0..Q {
                    let b = _mm512_set1_ps(*qp.add(q * dim + d));
                    acc[q][0] = _mm512_fmadd_ps(col, b, acc[q][0]);
                }
                d += 1;
            }
            for q in 0..Q {
                let mut v = acc[q][0];
                for part in acc[q].iter().skip(1) {
                    v = _mm512_add_ps(v, *part);
                }
                let top = &mut tops[q];
                let thr = _mm512_set1_ps(top.threshold());
                if _mm512_cmp_ps_mask::<_CMP_GT_OQ>(v, thr) != 0 {
                    let mut scores = [0f32; PANEL];
                    _mm512_storeu_ps(scores.as_mut_ptr(), v);
                    ctx.offer(p, &scores, top);
                }
            }
        }
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn dot(a: &[f32], b: &[f32]) -> f32 {
        let n = a.len().min(b.len());
        let (pa, pb) = (a.as_ptr(), b.as_ptr());
        let mut acc = [_mm256_setzero_ps(); 4];
        let mut i = 0;
        while i + 32 <= n {
            for (j, a4) in acc.iter_mut().enumerate() {
                let x = _mm256_loadu_ps(pa.add(i + 8 * j));
                let y = _mm256_loadu_ps(pb.add(i + 8 * j));
                *a4 = _mm256_fmadd_ps(x, y, *a4);
            }
            i += 32;
        }
        while i + 8 <= n {
            acc[0] = _mm256_fmadd_ps(
                _mm256_loadu_ps(pa.add(i)),
                _mm256_loadu_ps(pb.add(i)),
                acc[0],
            );
            i += 8;
        }
        let s = _mm256_add_ps(_mm256_add_ps(acc[0], acc[1]), _mm256_add_ps(acc[2], acc[3]));
        let mut lanes = [0f32; 8];
        _mm256_storeu_ps(lanes.as_mut_ptr(), s);
        let mut total: f32 = lanes.iter().sum();
        while i < n {
            total += *pa.add(i) * *pb.add(i);
            i += 1;
        }
        total
    }
}

/// Inner product over the common length of `a` and `b`.
pub(super) fn dot(a: &[f32], b: &[f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
        if has_avx2() {
            // SAFETY: AVX2 and FMA are available; `dot` reads only within both slices.
            return unsafe { x86::dot(a, b) };
        }
    }
    let mut acc = [0f32; 8];
    let mut ca = a.chunks_exact(8);
    let mut cb = b.chunks_exact(8);
    for (x, y) in (&mut ca).zip(&mut cb) {
        for j in 0..8 {
            acc[j] += x[j] * y[j];
        }
    }
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    acc.iter().sum::<f32>() + tail
}

#[cfg(test)]
mod tests {
    use super::super::tests::random_unit;
    use super::super::{Matrix, TopK};
    use super::*;

    /// Every kernel this CPU can run (portable always; AVX2 and AVX-512 where present), on
    /// both tile shapes, must give the portable kernel's hits.
    #[test]
    fn portable_and_simd_agree() {
        let dim = 19;
        let rows = random_unit(300, dim, 5);
        let m = Matrix::from_rows(&rows, dim);
        let qs = random_unit(6, dim, 6);
        let ctx = Ctx {
            panels: &m.panels,
            dim,
            n: 300,
            filter: None,
        };
        let n_panels = 300usize.div_ceil(PANEL);
        type Kernel = fn(&Ctx<'_>, Range<usize>, &[f32], &mut [TopK]);
        let mut kernels: Vec<(&str, Kernel, Kernel)> = vec![(
            "portable",
            |c, r, q, t| c.group_portable::<6, 1>(r, q, t),
            |c, r, q, t| c.group_portable::<3, 2>(r, q, t),
        )];
        #[cfg(target_arch = "x86_64")]
        {
            if has_avx2() {
                // SAFETY (both closures): AVX2 and FMA are present.
                kernels.push((
                    "avx2",
                    |c, r, q, t| unsafe { x86::group::<6, 1>(c, r, q, t) },
                    |c, r, q, t| unsafe { x86::group::<3, 2>(c, r, q, t) },
                ));
            }
            if has_avx512() {
                // SAFETY (both closures): AVX-512F is present.
                kernels.push((
                    "avx512",
                    |c, r, q, t| unsafe { x86::group512::<6, 1>(c, r, q, t) },
                    |c, r, q, t| unsafe { x86::group512::<3, 2>(c, r, q, t) },
                ));
            }
        }
        let mut want = vec![TopK::new(7); 6];
        ctx.group_portable::<6, 1>(0..n_panels, &qs, &mut want);
        let want: Vec<_> = want.into_iter().map(TopK::into_sorted).collect();
        for (name, six, three) in kernels {
            let mut a = vec![TopK::new(7); 6];
            six(&ctx, 0..n_panels, &qs, &mut a);
            let mut b = vec![TopK::new(7); 3];
            three(&ctx, 0..n_panels, &qs[..3 * dim], &mut b);
            for (q, got) in a.into_iter().chain(b).enumerate() {
                let got = got.into_sorted();
                let want = &want[q % 6];
                assert_eq!(got.len(), want.len(), "{name}");
                for (h, g) in got.iter().zip(want) {
                    assert_eq!(h.index, g.index, "{name}, query {q}");
                    assert!((h.score - g.score).abs() < 1e-5, "{name}, query {q}");
                }
            }
        }
    }

    #[test]
    fn dot_matches_scalar() {
        let a = random_unit(1, 131, 1);
        let b = random_unit(1, 131, 2);
        let want: f32 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
        assert!((dot(&a, &b) - want).abs() < 1e-5);
    }
}
