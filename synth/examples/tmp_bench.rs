//! temporary
use mcrl_synth::render::{render, Pose};
use mcrl_synth::terrain::TerrainMap;
use std::time::Instant;
fn main() {
    let map = TerrainMap::new(5);
    let mut img = Vec::new();
    let t = Instant::now();
    for k in 0..100 {
        let pose = Pose {
            x: k as f64,
            y: 3.0,
            roll: 0.0,
            pitch: 0.0,
            yaw: 0.3,
        };
        render(&map, &pose, 512, 272, false, &mut img);
    }
    println!("render {:.2} ms/frame", t.elapsed().as_secs_f64() * 10.0);
    let t = Instant::now();
    for _ in 0..100 {
        let mut jpeg = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 90)
            .encode(&img, 512, 272, image::ExtendedColorType::Rgb8)
            .unwrap();
    }
    println!("jpeg {:.2} ms/frame", t.elapsed().as_secs_f64() * 10.0);
    let t = Instant::now();
    let mut sim = mcrl_synth::sim::Sim::new(1, map.clone(), None);
    for _ in 0..24000 {
        sim.step();
    }
    println!("sim 60 s {:.2} ms", t.elapsed().as_secs_f64() * 1000.0);
}
