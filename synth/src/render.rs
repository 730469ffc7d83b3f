//! The forward camera: a pinhole camera 1.6 m above a locally flat ground plane, tilted down a
//! few degrees and rotated with the vehicle's roll, pitch and yaw, so the horizon moves with the
//! body. Pixels below the horizon intersect the ground and take the colour/texture of the
//! terrain class there (with distance haze); pixels above show sky, clouds and a tree line.
//! Rows are rendered in parallel with rayon; output is packed BGR8 or RGB8.

use crate::terrain::{vnoise, CellCache, TerrainMap};
use rayon::prelude::*;

/// Camera height above ground (m).
const CAM_HEIGHT: f64 = 1.6;
/// Downward tilt of the camera (rad).
const CAM_TILT: f64 = 0.06;
/// Horizontal field of view (rad).
const HFOV: f64 = 80.0 * std::f64::consts::PI / 180.0;

/// Vehicle pose for rendering.
#[derive(Debug, Clone, Copy)]
pub struct Pose {
    pub x: f64,
    pub y: f64,
    pub roll: f64,
    pub pitch: f64,
    pub yaw: f64,
}

type Mat3 = [[f64; 3]; 3];

fn mul(a: &Mat3, b: &Mat3) -> Mat3 {
    let mut m = [[0.0; 3]; 3];
    for (i, row) in m.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    m
}

/// Body-to-world rotation R = Rz(yaw)·Ry(pitch)·Rx(roll), times the camera tilt.
fn rotation(p: &Pose) -> Mat3 {
    let (sr, cr) = p.roll.sin_cos();
    let (sp, cp) = (p.pitch + CAM_TILT).sin_cos();
    let (sy, cy) = p.yaw.sin_cos();
    let rz = [[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]];
    let ry = [[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]];
    let rx = [[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]];
    mul(&rz, &mul(&ry, &rx))
}

/// Render one frame into `out` (`width·height·3` bytes); `bgr` selects the channel order.
pub fn render(
    map: &TerrainMap,
    pose: &Pose,
    width: u32,
    height: u32,
    bgr: bool,
    out: &mut Vec<u8>,
) {
    let (w, h) = (width as usize, height as usize);
    out.clear();
    out.resize(w * h * 3, 0);
    let r = rotation(pose);
    let f = (w as f64 / 2.0) / (HFOV / 2.0).tan();
    let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
    let seed_sky = 0xC10D;
    out.par_chunks_mut(w * 3).enumerate().for_each(|(v, row)| {
        let mut cache = CellCache::default();
        for u in 0..w {
            // Camera ray in body axes (x forward, y left, z up).
            let d = [f, -(u as f64 + 0.5 - cx), -(v as f64 + 0.5 - cy)];
            let dw = [
                r[0][0] * d[0] + r[0][1] * d[1] + r[0][2] * d[2],
                r[1][0] * d[0] + r[1][1] * d[1] + r[1][2] * d[2],
                r[2][0] * d[0] + r[2][1] * d[1] + r[2][2] * d[2],
            ];
            let horiz = (dw[0] * dw[0] + dw[1] * dw[1]).sqrt();
            let elev = dw[2] / horiz.max(1e-9);
            let c: [f32; 3] = if elev < -0.004 {
                let t = CAM_HEIGHT / -dw[2];
                let gx = pose.x + t * dw[0];
                let gy = pose.y + t * dw[1];
                let dist = t * horiz;
                let haze = (1.0 - (-dist / 70.0).exp()) as f32;
                let c = if dist < 300.0 {
                    let class = map.class_at_cached(gx, gy, &mut cache);
                    map.colour(class, gx, gy, dist)
                } else {
                    [190.0, 198.0, 205.0]
                };
                [
                    c[0] + (190.0 - c[0]) * haze,
                    c[1] + (198.0 - c[1]) * haze,
                    c[2] + (205.0 - c[2]) * haze,
                ]
            } else {
                // Seamless in azimuth: noise over the unit horizontal direction.
                let (hx, hy) = (dw[0] / horiz.max(1e-9), dw[1] / horiz.max(1e-9));
                let tree = 0.02 + 0.035 * vnoise(seed_sky, hx * 7.0 + 11.0, hy * 7.0 + 11.0) as f32;
                if (elev as f32) < tree {
                    let n = vnoise(seed_sky ^ 1, hx * 60.0, hy * 60.0 + elev * 120.0) as f32;
                    [40.0 + 25.0 * n, 62.0 + 30.0 * n, 38.0 + 15.0 * n]
                } else {
                    let e = (elev.min(1.0)) as f32;
                    // Clouds on a plane 1 km up, fading toward the horizon.
                    let k = 1000.0 / elev.max(0.02);
                    let cloud = vnoise(
                        seed_sky ^ 2,
                        (pose.x + hx * k) / 900.0,
                        (pose.y + hy * k) / 900.0,
                    ) as f32;
                    let fade = (elev as f32 * 6.0).min(1.0);
                    let cl = ((cloud - 0.55) * 3.0).clamp(0.0, 1.0) * fade;
                    let sky = [200.0 - 90.0 * e, 215.0 - 65.0 * e, 235.0 - 25.0 * e];
                    [
                        sky[0] + (240.0 - sky[0]) * cl,
                        sky[1] + (240.0 - sky[1]) * cl,
                        sky[2] + (242.0 - sky[2]) * cl,
                    ]
                }
            };
            let px = &mut row[u * 3..u * 3 + 3];
            let q = |x: f32| x.clamp(0.0, 255.0) as u8;
            if bgr {
                px.copy_from_slice(&[q(c[2]), q(c[1]), q(c[0])]);
            } else {
                px.copy_from_slice(&[q(c[0]), q(c[1]), q(c[2])]);
            }
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sky_on_top_ground_below_and_horizon_follows_pitch() {
        let map = TerrainMap::new(1);
        let pose = Pose {
            x: 0.0,
            y: 0.0,
            roll: 0.0,
            pitch: 0.0,
            yaw: 0.0,
        };
        let (w, h) = (64u32, 34u32);
        let mut img = Vec::new();
        render(&map, &pose, w, h, false, &mut img);
        let px = |img: &Vec<u8>, u: usize, v: usize| {
            let i = (v * w as usize + u) * 3;
            [img[i], img[i + 1], img[i + 2]]
        };
        let top = px(&img, 32, 0);
        assert!(top[2] > top[0], "sky is blue-ish: {top:?}");
        // Bottom row is ground close by: it matches the terrain colour at about 4–5 m ahead.
        let bottom = px(&img, 32, 33);
        assert_ne!(bottom, top);
        // Horizon row moves down when the nose pitches up (negative pitch).
        let horizon_row = |img: &Vec<u8>| {
            (0..h as usize)
                .find(|&v| px(img, 32, v)[2] < 150)
                .unwrap_or(0)
        };
        let h0 = horizon_row(&img);
        let mut up = Vec::new();
        render(
            &map,
            &Pose {
                pitch: -0.1,
                ..pose
            },
            w,
            h,
            false,
            &mut up,
        );
        assert!(horizon_row(&up) > h0);
    }
}
