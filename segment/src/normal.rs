//! Surface normals from dense depth and the camera intrinsics, the second input of OFF-Net
//! (its SNE module). Each pixel is back-projected to a 3-D point in the camera frame (x right,
//! y down, z forward); the normal is the cross product of the central differences of the
//! points along the row and the column, normalised and turned to face the camera. Pixels
//! without depth, or with a neighbour without, get the zero vector.

/// Normals (nx, ny, nz) per pixel, channel-major (3 × h × w), of a depth map in metres.
pub fn surface_normals(depth: &[f32], width: usize, height: usize, k: &[f64; 9]) -> Vec<f32> {
    let (fx, cx, fy, cy) = (k[0], k[2], k[4], k[5]);
    let n = width * height;
    let mut out = vec![0f32; 3 * n];
    if width < 3 || height < 3 || fx == 0.0 || fy == 0.0 || depth.len() < n {
        return out;
    }
    let point = |u: usize, v: usize| -> Option<[f64; 3]> {
        let z = depth[v * width + u] as f64;
        (z > 0.0).then(|| [z * (u as f64 - cx) / fx, z * (v as f64 - cy) / fy, z])
    };
    for v in 1..height - 1 {
        for u in 1..width - 1 {
            let (Some(l), Some(r), Some(t), Some(b), Some(p)) = (
                point(u - 1, v),
                point(u + 1, v),
                point(u, v - 1),
                point(u, v + 1),
                point(u, v),
            ) else {
                continue;
            };
            let du = [r[0] - l[0], r[1] - l[1], r[2] - l[2]];
            let dv = [b[0] - t[0], b[1] - t[1], b[2] - t[2]];
            let mut nrm = [
                du[1] * dv[2] - du[2] * dv[1],
                du[2] * dv[0] - du[0] * dv[2],
                du[0] * dv[1] - du[1] * dv[0],
            ];
            let len = (nrm[0] * nrm[0] + nrm[1] * nrm[1] + nrm[2] * nrm[2]).sqrt();
            if len < 1e-12 {
                continue;
            }
            // Face the camera: the normal points against the viewing ray.
            let sign = if nrm[0] * p[0] + nrm[1] * p[1] + nrm[2] * p[2] > 0.0 {
                -1.0
            } else {
                1.0
            };
            for (c, x) in nrm.iter_mut().enumerate() {
                *x *= sign / len;
                out[c * n + v * width + u] = *x as f32;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A level camera 1.6 m above flat ground: every ground pixel's normal points up, which in
    /// the camera frame (y down) is (0, -1, 0); a wall facing the camera gives (0, 0, -1).
    #[test]
    fn flat_ground_points_up_and_a_wall_faces_the_camera() {
        let (w, h) = (40usize, 30usize);
        let k = [50.0, 0.0, 20.0, 0.0, 50.0, 15.0, 0.0, 0.0, 1.0];
        let depth: Vec<f32> = (0..w * h)
            .map(|i| {
                let v = (i / w) as f64;
                if v > 15.5 {
                    (50.0 * 1.6 / (v - 15.0)) as f32
                } else {
                    0.0
                }
            })
            .collect();
        let n = surface_normals(&depth, w, h, &k);
        let at = |c: usize, u: usize, v: usize| n[c * w * h + v * w + u];
        for (u, v) in [(5, 20), (20, 25), (34, 18)] {
            assert!(at(0, u, v).abs() < 1e-4, "{u},{v}");
            assert!((at(1, u, v) + 1.0).abs() < 1e-4, "{u},{v}: {}", at(1, u, v));
            assert!(at(2, u, v).abs() < 1e-4, "{u},{v}");
        }
        // No depth above the horizon: zero normals.
        assert_eq!((at(0, 10, 5), at(1, 10, 5), at(2, 10, 5)), (0.0, 0.0, 0.0));
        let wall = vec![7.0f32; w * h];
        let n = surface_normals(&wall, w, h, &k);
        assert!((n[2 * w * h + 10 * w + 10] + 1.0).abs() < 1e-5);
    }
}
