//! End-to-end tests: written logs are deterministic, complete, physically plausible and readable
//! (MCAP through the `mcap` crate reader; bags through a record parser written here).

use mcrl_synth::{write_log, write_logs, Compression, Encoding, Format, ImageMode, SynthConfig};
use std::collections::BTreeMap;
use std::io::Read;

fn small(
    format: Format,
    encoding: Encoding,
    image: ImageMode,
    compression: Compression,
) -> SynthConfig {
    SynthConfig {
        logs: 1,
        seconds: 6.0,
        seed: 11,
        encoding,
        format,
        image,
        width: 64,
        height: 34,
        compression,
        chunk_size: 256 * 1024,
        ..SynthConfig::default()
    }
}

/// A message as read back: topic, schema name, schema text, log time, data.
struct Msg {
    topic: String,
    schema: String,
    log_ns: u64,
    data: Vec<u8>,
}

fn read_mcap(path: &std::path::Path) -> (Vec<Msg>, Vec<(String, String, String)>) {
    let bytes = std::fs::read(path).unwrap();
    let mut out = Vec::new();
    let mut schemas = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let s = m.channel.schema.as_ref().unwrap();
        schemas.insert(
            m.channel.topic.clone(),
            (
                s.name.clone(),
                s.encoding.clone(),
                m.channel.message_encoding.clone(),
            ),
        );
        out.push(Msg {
            topic: m.channel.topic.clone(),
            schema: s.name.clone(),
            log_ns: m.log_time,
            data: m.data.to_vec(),
        });
    }
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    assert_eq!(summary.stats.unwrap().message_count, out.len() as u64);
    (out, schemas.into_values().collect())
}

/// Minimal reader for the first fields of a message.
struct Rd<'a> {
    b: &'a [u8],
    pos: usize,
    cdr: bool,
}

impl<'a> Rd<'a> {
    fn new(b: &'a [u8], cdr: bool) -> Self {
        if cdr {
            assert_eq!(&b[..4], &[0, 1, 0, 0]);
        }
        Rd {
            b,
            pos: if cdr { 4 } else { 0 },
            cdr,
        }
    }
    fn align(&mut self, n: usize) {
        if self.cdr {
            let rel = self.pos - 4;
            self.pos += (n - rel % n) % n;
        }
    }
    fn u32(&mut self) -> u32 {
        self.align(4);
        let v = u32::from_le_bytes(self.b[self.pos..self.pos + 4].try_into().unwrap());
        self.pos += 4;
        v
    }
    fn f32(&mut self) -> f32 {
        f32::from_bits(self.u32())
    }
    fn f64(&mut self) -> f64 {
        self.align(8);
        let v = f64::from_le_bytes(self.b[self.pos..self.pos + 8].try_into().unwrap());
        self.pos += 8;
        v
    }
    fn string(&mut self) -> String {
        let n = self.u32() as usize;
        let n2 = if self.cdr { n - 1 } else { n };
        let s = String::from_utf8(self.b[self.pos..self.pos + n2].to_vec()).unwrap();
        self.pos += n;
        s
    }
    /// Header → stamp in ns.
    fn header(&mut self) -> u64 {
        if !self.cdr {
            self.u32();
        }
        let sec = self.u32() as u64;
        let nsec = self.u32() as u64;
        self.string();
        sec * 1_000_000_000 + nsec
    }
}

fn check_content(msgs: &[Msg], cdr: bool, seconds: f64, cam: &str) {
    let mut by_topic: BTreeMap<&str, Vec<&Msg>> = BTreeMap::new();
    for m in msgs {
        by_topic.entry(m.topic.as_str()).or_default().push(m);
    }
    let expect = [
        ("/multisense/imu/imu_data", 400.0),
        ("/odometry/filtered_odom", 50.0),
        ("/cmd", 100.0),
        ("/controls", 50.0),
        ("/shock_pos", 50.0),
        ("/wheel_rpm", 50.0),
        ("/multisense/left/image_rect_color", 10.0),
    ];
    assert_eq!(by_topic.len(), 7, "{:?}", by_topic.keys());
    for (topic, hz) in expect {
        let ms = &by_topic[topic];
        let stamps: Vec<u64> = ms.iter().map(|m| Rd::new(&m.data, cdr).header()).collect();
        // Rate measured from stamps, and count against the duration (start offsets < 0.4 s).
        let span = (stamps[stamps.len() - 1] - stamps[0]) as f64 / 1e9;
        let rate = (stamps.len() - 1) as f64 / span;
        assert!((rate - hz).abs() / hz < 0.01, "{topic}: {rate} Hz");
        assert!(
            ms.len() as f64 > hz * (seconds - 0.45) && (ms.len() as f64) <= hz * seconds + 1.0,
            "{topic}: {}",
            ms.len()
        );
        for w in stamps.windows(2) {
            assert!(w[1] > w[0], "{topic}: stamps increase");
        }
        for (m, st) in ms.iter().zip(&stamps) {
            assert!(
                m.log_ns > *st && m.log_ns - st < 60_000_000,
                "{topic}: log time = stamp + latency"
            );
            assert!(*st > 1_600_000_000_000_000_000, "{topic}: a 2021 stamp");
        }
    }
    // Log times never go backwards.
    for w in msgs.windows(2) {
        assert!(w[1].log_ns >= w[0].log_ns);
    }
    // Physical ranges.
    let mut accel_z = Vec::new();
    for m in &by_topic["/multisense/imu/imu_data"] {
        let mut r = Rd::new(&m.data, cdr);
        r.header();
        let q: Vec<f64> = (0..4).map(|_| r.f64()).collect();
        assert_eq!(q, [0.0, 0.0, 0.0, 1.0]);
        (0..9).for_each(|_| {
            r.f64();
        });
        let gyro: Vec<f64> = (0..3).map(|_| r.f64()).collect();
        (0..9).for_each(|_| {
            r.f64();
        });
        let acc: Vec<f64> = (0..3).map(|_| r.f64()).collect();
        assert!(gyro.iter().all(|g| g.abs() < 5.0), "{gyro:?}");
        assert!(
            acc[0].abs() < 30.0 && acc[1].abs() < 30.0 && (acc[2] - 9.81).abs() < 30.0,
            "{acc:?}"
        );
        accel_z.push(acc[2]);
    }
    let mean = accel_z.iter().sum::<f64>() / accel_z.len() as f64;
    assert!((mean - 9.81).abs() < 0.5, "mean accel_z {mean}");
    for m in &by_topic["/odometry/filtered_odom"] {
        let mut r = Rd::new(&m.data, cdr);
        r.header();
        assert_eq!(r.string(), "base_link");
        let p: Vec<f64> = (0..3).map(|_| r.f64()).collect();
        let q: Vec<f64> = (0..4).map(|_| r.f64()).collect();
        assert!(p.iter().all(|x| x.is_finite() && x.abs() < 10_000.0));
        let n: f64 = q.iter().map(|x| x * x).sum();
        assert!((n - 1.0).abs() < 1e-9);
    }
    for m in &by_topic["/cmd"] {
        let mut r = Rd::new(&m.data, cdr);
        r.header();
        let v: Vec<f64> = (0..6).map(|_| r.f64()).collect();
        assert!(
            (0.0..=1.0).contains(&v[0]) && (-1.0..=1.0).contains(&v[5]),
            "{v:?}"
        );
    }
    for m in &by_topic["/controls"] {
        let mut r = Rd::new(&m.data, cdr);
        r.header();
        let (t, b) = (r.f32(), r.f32());
        assert!((0.0..=100.0).contains(&t) && (0.0..=100.0).contains(&b));
    }
    for (topic, lo, hi) in [("/shock_pos", 5.0, 200.0), ("/wheel_rpm", 0.0, 2000.0)] {
        for m in &by_topic[topic] {
            let mut r = Rd::new(&m.data, cdr);
            r.header();
            let v: Vec<f32> = (0..4).map(|_| r.f32()).collect();
            assert!(v.iter().all(|x| (lo..=hi).contains(x)), "{topic}: {v:?}");
            assert_eq!(
                r.pos,
                m.data.len(),
                "{topic}: nothing after the four fields"
            );
        }
    }
    // The camera decodes to the configured size.
    let img = by_topic["/multisense/left/image_rect_color"][0];
    assert_eq!(img.schema, cam);
    let mut r = Rd::new(&img.data, cdr);
    r.header();
    if cam.ends_with("CompressedImage") {
        assert_eq!(r.string(), "jpeg");
        let n = r.u32() as usize;
        let dec = image::load_from_memory(&img.data[r.pos..r.pos + n]).unwrap();
        assert_eq!((dec.width(), dec.height()), (64, 34));
    } else {
        assert_eq!((r.u32(), r.u32()), (34, 64));
        assert_eq!(r.string(), "bgr8");
        r.pos += 1;
        assert_eq!(r.u32(), 64 * 3);
        assert_eq!(r.u32(), 64 * 34 * 3);
    }
}

#[test]
fn mcap_ros1_jpeg_zstd_reads_back() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = small(
        Format::Mcap,
        Encoding::Ros1,
        ImageMode::Jpeg,
        Compression::Zstd,
    );
    let total = std::sync::atomic::AtomicU64::new(0);
    let logs = write_logs(dir.path(), &cfg, &|b| {
        total.fetch_add(b, std::sync::atomic::Ordering::Relaxed);
    })
    .unwrap();
    assert_eq!(logs.len(), 1);
    assert_eq!(total.into_inner(), logs[0].bytes);
    let (msgs, schemas) = read_mcap(&logs[0].path);
    assert_eq!(msgs.len() as u64, logs[0].messages);
    assert!(schemas
        .iter()
        .all(|(_, enc, menc)| enc == "ros1msg" && menc == "ros1"));
    check_content(&msgs, false, cfg.seconds, "sensor_msgs/CompressedImage");
}

#[test]
fn mcap_cdr_raw_lz4_reads_back() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = small(
        Format::Mcap,
        Encoding::Cdr,
        ImageMode::Raw,
        Compression::Lz4,
    );
    let log = write_log(&dir.path().join("x.mcap"), &cfg, 0).unwrap();
    assert_eq!(log.log_id, "x");
    let (msgs, schemas) = read_mcap(&log.path);
    assert!(schemas
        .iter()
        .all(|(_, enc, menc)| enc == "ros2msg" && menc == "cdr"));
    assert!(schemas
        .iter()
        .any(|(n, _, _)| n == "racepak/msg/RpControls"));
    check_content(&msgs, true, cfg.seconds, "sensor_msgs/msg/Image");
}

#[test]
fn mcap_uncompressed_reads_back() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = small(
        Format::Mcap,
        Encoding::Ros1,
        ImageMode::Raw,
        Compression::None,
    );
    let log = write_log(&dir.path().join("y.mcap"), &cfg, 2).unwrap();
    let (msgs, _) = read_mcap(&log.path);
    check_content(&msgs, false, cfg.seconds, "sensor_msgs/Image");
}

/// Parse a bag v2.0: returns messages in file order (with their connection's topic/type) and
/// checks the index records against the chunk contents.
fn read_bag(path: &std::path::Path) -> Vec<Msg> {
    let b = std::fs::read(path).unwrap();
    assert!(b.starts_with(b"#ROSBAG V2.0\n"));
    fn fields(h: &[u8]) -> BTreeMap<String, Vec<u8>> {
        let mut m = BTreeMap::new();
        let mut p = 0;
        while p < h.len() {
            let n = u32::from_le_bytes(h[p..p + 4].try_into().unwrap()) as usize;
            let f = &h[p + 4..p + 4 + n];
            let eq = f.iter().position(|c| *c == b'=').unwrap();
            m.insert(
                String::from_utf8(f[..eq].to_vec()).unwrap(),
                f[eq + 1..].to_vec(),
            );
            p += 4 + n;
        }
        m
    }
    type Record<'a> = (usize, BTreeMap<String, Vec<u8>>, &'a [u8]);
    fn records(b: &[u8]) -> Vec<Record<'_>> {
        let mut out = Vec::new();
        let mut p = 0;
        while p < b.len() {
            let hl = u32::from_le_bytes(b[p..p + 4].try_into().unwrap()) as usize;
            let h = fields(&b[p + 4..p + 4 + hl]);
            let dl = u32::from_le_bytes(b[p + 4 + hl..p + 8 + hl].try_into().unwrap()) as usize;
            out.push((p, h, &b[p + 8 + hl..p + 8 + hl + dl]));
            p += 8 + hl + dl;
        }
        out
    }
    let u32f = |v: &Vec<u8>| u32::from_le_bytes(v[..4].try_into().unwrap());
    let recs = records(&b[13..]);
    let (_, bh, pad) = &recs[0];
    assert_eq!(bh["op"], [3]);
    assert_eq!(
        4 + 4
            + pad.len()
            + recs[0]
                .1
                .iter()
                .map(|(k, v)| 4 + k.len() + 1 + v.len())
                .sum::<usize>(),
        4096
    );
    let index_pos = u64::from_le_bytes(bh["index_pos"][..8].try_into().unwrap()) as usize;
    let conn_count = u32f(&bh["conn_count"]);
    let chunk_count = u32f(&bh["chunk_count"]);
    let mut conns: BTreeMap<u32, (String, String, String)> = BTreeMap::new();
    let mut msgs = Vec::new();
    let mut chunks_seen = 0;
    let mut chunk_infos = 0;
    let mut chunk_positions = Vec::new();
    let mut last_chunk: Option<Vec<u8>> = None;
    for (pos, h, data) in &recs[1..] {
        let abs = pos + 13;
        match h["op"][0] {
            5 => {
                assert!(abs < index_pos);
                chunks_seen += 1;
                chunk_positions.push(abs as u64);
                let size = u32f(&h["size"]) as usize;
                let raw = match std::str::from_utf8(&h["compression"]).unwrap() {
                    "none" => data.to_vec(),
                    "bz2" => {
                        let mut v = Vec::new();
                        bzip2::read::BzDecoder::new(*data)
                            .read_to_end(&mut v)
                            .unwrap();
                        v
                    }
                    "lz4" => {
                        let mut v = Vec::new();
                        lz4_flex::frame::FrameDecoder::new(*data)
                            .read_to_end(&mut v)
                            .unwrap();
                        v
                    }
                    c => panic!("compression {c}"),
                };
                assert_eq!(raw.len(), size);
                for (_, ih, idata) in records(&raw) {
                    match ih["op"][0] {
                        7 => {
                            let c = fields(idata);
                            let s = |k: &str| String::from_utf8(c[k].clone()).unwrap();
                            conns.insert(u32f(&ih["conn"]), (s("topic"), s("type"), s("md5sum")));
                        }
                        2 => {
                            let c = &conns[&u32f(&ih["conn"])];
                            let t = &ih["time"];
                            let ns = u32f(&t[..4].to_vec()) as u64 * 1_000_000_000
                                + u32f(&t[4..].to_vec()) as u64;
                            msgs.push(Msg {
                                topic: c.0.clone(),
                                schema: c.1.clone(),
                                log_ns: ns,
                                data: idata.to_vec(),
                            });
                        }
                        op => panic!("op {op} inside a chunk"),
                    }
                }
                last_chunk = Some(raw);
            }
            4 => {
                let raw = last_chunk.as_ref().unwrap();
                let count = u32f(&h["count"]) as usize;
                assert_eq!(data.len(), count * 12);
                for e in data.chunks(12) {
                    let off = u32::from_le_bytes(e[8..12].try_into().unwrap()) as usize;
                    let hl = u32::from_le_bytes(raw[off..off + 4].try_into().unwrap()) as usize;
                    let mh = fields(&raw[off + 4..off + 4 + hl]);
                    assert_eq!(mh["op"], [2]);
                    assert_eq!(mh["conn"], h["conn"]);
                    assert_eq!(&mh["time"][..], &e[..8]);
                }
            }
            7 => {
                assert!(abs >= index_pos);
                let c = fields(data);
                assert!(c.contains_key("message_definition") && c.contains_key("md5sum"));
            }
            6 => {
                let p = u64::from_le_bytes(h["chunk_pos"][..8].try_into().unwrap());
                assert_eq!(p, chunk_positions[chunk_infos]);
                chunk_infos += 1;
            }
            op => panic!("unexpected op {op}"),
        }
    }
    assert_eq!(chunks_seen, chunk_count as usize);
    assert_eq!(chunk_infos, chunks_seen);
    assert_eq!(conns.len(), conn_count as usize);
    let md5: BTreeMap<_, _> = conns
        .values()
        .map(|(_, ty, m)| (ty.clone(), m.clone()))
        .collect();
    assert_eq!(md5["sensor_msgs/Imu"], "6a62c6daae103f4ff57a132d6f95cec2");
    msgs
}

#[test]
fn bags_parse_with_every_compression() {
    for c in [Compression::Bz2, Compression::Lz4, Compression::None] {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = small(Format::Bag, Encoding::Cdr, ImageMode::Jpeg, c);
        cfg.chunk_size = 64 * 1024;
        let log = write_log(&dir.path().join("20210910_13.bag"), &cfg, 0).unwrap();
        let msgs = read_bag(&log.path);
        assert_eq!(msgs.len() as u64, log.messages);
        check_content(&msgs, false, cfg.seconds, "sensor_msgs/CompressedImage");
    }
}

#[test]
fn same_seed_same_bytes_and_names_at_any_thread_count() {
    let one_thread = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    for format in [Format::Mcap, Format::Bag] {
        let (a, b) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let mut cfg = small(format, Encoding::Ros1, ImageMode::Jpeg, Compression::Lz4);
        cfg.logs = 3;
        cfg.seconds = 2.0;
        // Logs are written in parallel on the global pool; on one thread, one after another.
        let la = write_logs(a.path(), &cfg, &|_| {}).unwrap();
        let lb = one_thread
            .install(|| write_logs(b.path(), &cfg, &|_| {}))
            .unwrap();
        assert_eq!(la.len(), 3);
        for (x, y) in la.iter().zip(&lb) {
            assert_eq!(x.log_id, y.log_id);
            assert_eq!(
                std::fs::read(&x.path).unwrap(),
                std::fs::read(&y.path).unwrap()
            );
        }
        assert_ne!(la[0].log_id, la[1].log_id);
        assert_ne!(
            std::fs::read(&la[0].path).unwrap(),
            std::fs::read(&la[1].path).unwrap()
        );
        cfg.seed = 12;
        let c = tempfile::tempdir().unwrap();
        let lc = write_logs(c.path(), &cfg, &|_| {}).unwrap();
        assert_ne!(
            std::fs::read(&lc[0].path).unwrap(),
            std::fs::read(&la[0].path).unwrap()
        );
    }
}

#[test]
fn names_look_like_tartandrive_and_are_unique() {
    let names: Vec<String> = (0..3000).map(|i| mcrl_synth::log_name(5, i)).collect();
    let set: std::collections::BTreeSet<_> = names.iter().collect();
    assert_eq!(set.len(), names.len());
    let n = &names[0];
    assert_eq!(n.len(), 11);
    assert!(n.starts_with("2021") && n.as_bytes()[8] == b'_');
}

#[test]
fn bad_configs_are_refused_with_a_sentence() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = SynthConfig {
        seconds: 0.0,
        ..SynthConfig::default()
    };
    let e = write_logs(dir.path(), &cfg, &|_| {}).unwrap_err();
    assert!(e.to_string().contains("seconds must be"), "{e}");
    let cfg = SynthConfig {
        compression: Compression::Bz2,
        ..SynthConfig::default()
    };
    assert!(write_logs(dir.path(), &cfg, &|_| {}).is_err());
}

#[test]
fn cli_spellings_parse() {
    assert_eq!("CDR".parse::<Encoding>().unwrap(), Encoding::Cdr);
    assert_eq!("bag".parse::<Format>().unwrap(), Format::Bag);
    assert_eq!("raw".parse::<ImageMode>().unwrap(), ImageMode::Raw);
    assert_eq!("none".parse::<Compression>().unwrap(), Compression::None);
    let e = "brotli".parse::<Compression>().unwrap_err().to_string();
    assert!(e.contains("unknown compression \"brotli\""), "{e}");
}
