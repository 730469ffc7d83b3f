//! The ground: an infinite 2-D map of Voronoi-ish terrain patches (jittered-grid cells with a
//! domain warp for organic borders), a gentle height field, the per-class locomotion
//! properties, and the per-class procedural colour/texture the camera sees.
//!
//! Everything here is a pure function of (seed, x, y) built on integer hashing, so rendering can
//! run in parallel and stays bit-for-bit deterministic.

/// Terrain classes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Terrain {
    /// Packed dirt track: smooth, fast, light vibration.
    Dirt,
    /// Grass: soft, low-amplitude low-frequency vibration, some rolling resistance.
    Grass,
    /// Gravel: high-frequency buzz, a little slip.
    Gravel,
    /// Rocks: large broadband shocks, big suspension travel, slow.
    Rocks,
    /// Mud and puddles: low-frequency wallowing, sinkage, strong wheel slip, slow.
    Mud,
}

impl Terrain {
    /// All classes, in index order.
    pub const ALL: [Terrain; 5] = [
        Terrain::Dirt,
        Terrain::Grass,
        Terrain::Gravel,
        Terrain::Rocks,
        Terrain::Mud,
    ];

    /// Stable lowercase name.
    pub fn name(self) -> &'static str {
        match self {
            Terrain::Dirt => "dirt",
            Terrain::Grass => "grass",
            Terrain::Gravel => "gravel",
            Terrain::Rocks => "rocks",
            Terrain::Mud => "mud",
        }
    }

    /// How the class feels to the vehicle.
    pub fn props(self) -> Props {
        match self {
            Terrain::Dirt => Props {
                rolling: 0.030,
                vib_amp: 0.22,
                vib_freq: 7.0,
                vib_zeta: 0.40,
                rough_mm: 3.0,
                sink_mm: 0.0,
                slip: 0.04,
                grip: 1.0,
            },
            Terrain::Grass => Props {
                rolling: 0.050,
                vib_amp: 0.50,
                vib_freq: 3.5,
                vib_zeta: 0.30,
                rough_mm: 5.0,
                sink_mm: 3.0,
                slip: 0.10,
                grip: 0.9,
            },
            Terrain::Gravel => Props {
                rolling: 0.045,
                vib_amp: 2.20,
                vib_freq: 16.0,
                vib_zeta: 0.12,
                rough_mm: 6.0,
                sink_mm: 1.0,
                slip: 0.12,
                grip: 0.85,
            },
            Terrain::Rocks => Props {
                rolling: 0.075,
                vib_amp: 5.50,
                vib_freq: 9.0,
                vib_zeta: 0.85,
                rough_mm: 22.0,
                sink_mm: 0.0,
                slip: 0.06,
                grip: 0.95,
            },
            Terrain::Mud => Props {
                rolling: 0.095,
                vib_amp: 2.00,
                vib_freq: 1.3,
                vib_zeta: 0.22,
                rough_mm: 12.0,
                sink_mm: 18.0,
                slip: 0.55,
                grip: 0.55,
            },
        }
    }
}

/// Locomotion properties of a terrain class.
#[derive(Debug, Clone, Copy)]
pub struct Props {
    /// Rolling-resistance coefficient (deceleration = rolling · g).
    pub rolling: f64,
    /// Vertical vibration std (m/s²) at 5 m/s.
    pub vib_amp: f64,
    /// Vibration centre frequency (Hz) at 5 m/s; scales with speed.
    pub vib_freq: f64,
    /// Damping ratio of the vibration resonance (large = broadband).
    pub vib_zeta: f64,
    /// Low-frequency ground roughness seen by the shocks (mm).
    pub rough_mm: f64,
    /// Static sinkage added to shock compression (mm).
    pub sink_mm: f64,
    /// Wheel slip per unit throttle (fraction of wheel speed).
    pub slip: f64,
    /// Lateral grip (yaw-rate factor, 1 = kinematic).
    pub grip: f64,
}

#[inline]
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A hash of (seed, i, j) mapped to [0, 1).
#[inline]
pub fn hash01(seed: u64, i: i64, j: i64) -> f64 {
    let h = mix(seed
        ^ (i as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)
        ^ (j as u64).wrapping_mul(0xc2b2_ae3d_27d4_eb4f));
    (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Two independent [0, 1) values from one hash of (seed, i, j).
#[inline]
fn hash2(seed: u64, i: i64, j: i64) -> (f64, f64) {
    let h = mix(seed
        ^ (i as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)
        ^ (j as u64).wrapping_mul(0xc2b2_ae3d_27d4_eb4f));
    (
        (h >> 32) as f64 * (1.0 / 4_294_967_296.0),
        (h & 0xffff_ffff) as f64 * (1.0 / 4_294_967_296.0),
    )
}

/// Two independent smooth value noises in [0, 1] sharing one lattice.
#[inline]
fn vnoise2(seed: u64, x: f64, y: f64) -> (f64, f64) {
    let xf = x.floor();
    let yf = y.floor();
    let (i, j) = (xf as i64, yf as i64);
    let (fx, fy) = (x - xf, y - yf);
    let sx = fx * fx * (3.0 - 2.0 * fx);
    let sy = fy * fy * (3.0 - 2.0 * fy);
    let a = hash2(seed, i, j);
    let b = hash2(seed, i + 1, j);
    let c = hash2(seed, i, j + 1);
    let d = hash2(seed, i + 1, j + 1);
    let l = |a: f64, b: f64, c: f64, d: f64| {
        let ab = a + (b - a) * sx;
        let cd = c + (d - c) * sx;
        ab + (cd - ab) * sy
    };
    (l(a.0, b.0, c.0, d.0), l(a.1, b.1, c.1, d.1))
}

/// Smooth value noise in [0, 1] with unit lattice spacing.
#[inline]
pub fn vnoise(seed: u64, x: f64, y: f64) -> f64 {
    let xf = x.floor();
    let yf = y.floor();
    let (i, j) = (xf as i64, yf as i64);
    let (fx, fy) = (x - xf, y - yf);
    let sx = fx * fx * (3.0 - 2.0 * fx);
    let sy = fy * fy * (3.0 - 2.0 * fy);
    let a = hash01(seed, i, j);
    let b = hash01(seed, i + 1, j);
    let c = hash01(seed, i, j + 1);
    let d = hash01(seed, i + 1, j + 1);
    let ab = a + (b - a) * sx;
    let cd = c + (d - c) * sx;
    ab + (cd - ab) * sy
}

/// The 3×3 patch seeds around the last queried cell.
#[derive(Debug, Clone)]
pub struct CellCache {
    cell: Option<(i64, i64)>,
    points: [(f64, f64); 9],
    classes: [Terrain; 9],
}

impl Default for CellCache {
    fn default() -> Self {
        CellCache {
            cell: None,
            points: [(0.0, 0.0); 9],
            classes: [Terrain::Dirt; 9],
        }
    }
}

/// The terrain map of one log.
#[derive(Debug, Clone)]
pub struct TerrainMap {
    seed: u64,
    /// Patch cell size (m).
    cell: f64,
}

impl TerrainMap {
    pub fn new(seed: u64) -> Self {
        TerrainMap { seed, cell: 28.0 }
    }

    /// The class of the patch whose seed lies in grid cell (i, j).
    pub fn class_of_cell(&self, i: i64, j: i64) -> Terrain {
        let u = hash01(self.seed ^ 0x5151, i, j);
        // Dirt 30 %, grass 25 %, gravel 18 %, rocks 13 %, mud 14 %.
        match u {
            u if u < 0.30 => Terrain::Dirt,
            u if u < 0.55 => Terrain::Grass,
            u if u < 0.73 => Terrain::Gravel,
            u if u < 0.86 => Terrain::Rocks,
            _ => Terrain::Mud,
        }
    }

    /// The terrain class at world position (x, y) in metres.
    pub fn class_at(&self, x: f64, y: f64) -> Terrain {
        self.class_at_cached(x, y, &mut CellCache::default())
    }

    /// [`Self::class_at`] reusing the patch seeds of the previous query's cell (renderer rows).
    pub fn class_at_cached(&self, x: f64, y: f64, cache: &mut CellCache) -> Terrain {
        let w = 7.0;
        let (nx, ny) = vnoise2(self.seed ^ 0x77, x / 13.0, y / 13.0);
        let gx = (x + w * (nx - 0.5) * 2.0) / self.cell;
        let gy = (y + w * (ny - 0.5) * 2.0) / self.cell;
        let (ci, cj) = (gx.floor() as i64, gy.floor() as i64);
        if cache.cell != Some((ci, cj)) {
            cache.cell = Some((ci, cj));
            let mut k = 0;
            for di in -1..=1 {
                for dj in -1..=1 {
                    let (i, j) = (ci + di, cj + dj);
                    let (hx, hy) = hash2(self.seed ^ 0x11, i, j);
                    cache.points[k] = (i as f64 + 0.15 + 0.7 * hx, j as f64 + 0.15 + 0.7 * hy);
                    cache.classes[k] = self.class_of_cell(i, j);
                    k += 1;
                }
            }
        }
        let mut best = f64::MAX;
        let mut class = cache.classes[4];
        for (p, c) in cache.points.iter().zip(&cache.classes) {
            let d = (p.0 - gx) * (p.0 - gx) + (p.1 - gy) * (p.1 - gy);
            if d < best {
                best = d;
                class = *c;
            }
        }
        class
    }

    /// Ground height (m): gentle rolling hills, a few metres over a hundred.
    pub fn height(&self, x: f64, y: f64) -> f64 {
        4.0 * vnoise(self.seed ^ 0x99, x / 90.0, y / 90.0)
            + 1.2 * vnoise(self.seed ^ 0x9a, x / 31.0, y / 31.0)
    }

    /// Ground colour (linear-ish sRGB, 0..255) of terrain `t` at (x, y), seen from `dist` metres.
    pub fn colour(&self, t: Terrain, x: f64, y: f64, dist: f64) -> [f32; 3] {
        let s = self.seed;
        // Fine detail fades with distance (cheap anti-aliasing).
        let fine = (1.0 / (1.0 + dist / 9.0)) as f32;
        match t {
            Terrain::Dirt => {
                let n = vnoise(s ^ 1, x * 3.0, y * 3.0) as f32 - 0.5;
                let m = vnoise(s ^ 2, x / 4.0, y / 4.0) as f32 - 0.5;
                let k = 1.0 + 0.25 * n * fine + 0.18 * m;
                [152.0 * k, 117.0 * k, 80.0 * k]
            }
            Terrain::Grass => {
                let blades = vnoise(s ^ 3, x * 14.0, y * 5.0) as f32 - 0.5;
                let patch = vnoise(s ^ 4, x / 2.5, y / 2.5) as f32;
                let k = 1.0 + 0.45 * blades * fine;
                // Mix green with dry yellow-green patches.
                let g = [
                    58.0 + 50.0 * patch,
                    112.0 + 25.0 * patch,
                    38.0 + 10.0 * patch,
                ];
                [g[0] * k, g[1] * k, g[2] * k]
            }
            Terrain::Gravel => {
                let q = 0.045;
                let speck =
                    hash01(s ^ 5, (x / q).floor() as i64, (y / q).floor() as i64) as f32 - 0.5;
                let m = vnoise(s ^ 6, x / 3.0, y / 3.0) as f32 - 0.5;
                let k = 1.0 + 0.7 * speck * fine + 0.1 * m;
                [138.0 * k, 134.0 * k, 126.0 * k]
            }
            Terrain::Rocks => {
                // Stones of two sizes on dark soil, lit from one side for relief.
                let big = vnoise(s ^ 7, x * 1.6, y * 1.6);
                let small = vnoise(s ^ 8, x * 4.5, y * 4.5);
                let r = big.max(small * 0.95) as f32;
                if r > 0.56 {
                    let gx = (vnoise(s ^ 7, (x + 0.08) * 1.6, y * 1.6) - big) as f32;
                    let shade = (0.95 + 4.0 * gx + 0.4 * (r - 0.56)).clamp(0.55, 1.25);
                    [146.0 * shade, 138.0 * shade, 128.0 * shade]
                } else {
                    let shade = 0.5 + 0.6 * r;
                    [80.0 * shade, 66.0 * shade, 52.0 * shade]
                }
            }
            Terrain::Mud => {
                let puddle = vnoise(s ^ 9, x / 3.0, y / 3.0) as f32;
                let n = vnoise(s ^ 10, x * 2.0, y * 2.0) as f32 - 0.5;
                if puddle > 0.58 {
                    // Standing water reflecting a pale sky, with ripples.
                    let rip = vnoise(s ^ 11, x * 6.0, y * 1.5) as f32 - 0.5;
                    let k = 1.0 + 0.15 * rip * fine;
                    [118.0 * k, 128.0 * k, 140.0 * k]
                } else {
                    let k = 1.0 + 0.3 * n * fine;
                    [82.0 * k, 60.0 * k, 40.0 * k]
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn map_has_all_classes_in_patches() {
        let m = TerrainMap::new(42);
        let mut counts = [0usize; 5];
        let mut changes = 0;
        let mut prev = m.class_at(0.0, 0.0);
        for k in 0..4000 {
            let t = m.class_at(k as f64 * 0.5, 17.0);
            counts[Terrain::ALL.iter().position(|c| *c == t).unwrap()] += 1;
            if t != prev {
                changes += 1;
            }
            prev = t;
        }
        assert!(counts.iter().all(|&c| c > 0), "{counts:?}");
        // Patches tens of metres wide: 2 km crosses tens of borders, not thousands.
        assert!((10..400).contains(&changes), "{changes}");
    }
}
