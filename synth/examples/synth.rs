//! Write synthetic logs from the command line without the main CLI:
//! `cargo run --release -p mcrl-synth --example synth -- OUT_DIR [SECONDS] [LOGS] [mcap|bag] [jpeg|raw] [ros1|cdr]`.

use mcrl_synth::{write_logs, Encoding, Format, ImageMode, SynthConfig};
use std::path::PathBuf;
use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let out = PathBuf::from(
        args.first()
            .ok_or("usage: synth OUT_DIR [SECONDS] [LOGS] [mcap|bag] [jpeg|raw] [ros1|cdr]")?,
    );
    let mut cfg = SynthConfig::default();
    if let Some(s) = args.get(1) {
        cfg.seconds = s.parse()?;
    }
    if let Some(n) = args.get(2) {
        cfg.logs = n.parse()?;
    }
    if args.get(3).map(String::as_str) == Some("bag") {
        cfg.format = Format::Bag;
    }
    if args.get(4).map(String::as_str) == Some("raw") {
        cfg.image = ImageMode::Raw;
    }
    if args.get(5).map(String::as_str) == Some("cdr") {
        cfg.encoding = Encoding::Cdr;
    }
    let t = Instant::now();
    for log in write_logs(&out, &cfg, &|_| {})? {
        println!(
            "{} {} messages {} bytes",
            log.path.display(),
            log.messages,
            log.bytes
        );
    }
    println!("{:.2} s", t.elapsed().as_secs_f64());
    Ok(())
}
