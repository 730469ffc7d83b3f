//! Prometheus metrics, hand-rolled: request counts by route/method/status, a latency histogram
//! by route, and gauges for the index (filled in at scrape time from the current catalog).

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::Mutex;
use std::time::Duration;

use crate::catalog::Catalog;
use crate::limits::Limits;

const BUCKETS: [f64; 12] = [
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 5.0,
];

#[derive(Default)]
struct Histogram {
    counts: [u64; BUCKETS.len()],
    sum: f64,
    count: u64,
}

#[derive(Default)]
struct Inner {
    requests: BTreeMap<(String, String, u16), u64>,
    latency: BTreeMap<String, Histogram>,
    reloads_ok: u64,
    reloads_failed: u64,
}

/// Shared metrics registry.
#[derive(Default)]
pub struct Metrics {
    inner: Mutex<Inner>,
}

impl Metrics {
    pub fn observe(&self, route: &str, method: &str, status: u16, elapsed: Duration) {
        let Ok(mut m) = self.inner.lock() else { return };
        *m.requests
            .entry((route.to_string(), method.to_string(), status))
            .or_default() += 1;
        let h = m.latency.entry(route.to_string()).or_default();
        let s = elapsed.as_secs_f64();
        for (i, b) in BUCKETS.iter().enumerate() {
            if s <= *b {
                h.counts[i] += 1;
            }
        }
        h.sum += s;
        h.count += 1;
    }

    pub fn reload(&self, ok: bool) {
        if let Ok(mut m) = self.inner.lock() {
            if ok {
                m.reloads_ok += 1;
            } else {
                m.reloads_failed += 1;
            }
        }
    }

    /// The Prometheus text exposition: requests, the index, the admission gates and memory.
    pub fn render(&self, catalog: &Catalog, limits: &Limits, memory_bound: usize) -> String {
        let mut out = String::new();
        if let Ok(m) = self.inner.lock() {
            requests(&mut out, &m);
            latency(&mut out, &m);
            index(&mut out, catalog);
            damage(&mut out, catalog);
            reloads(&mut out, &m);
        }
        gates(&mut out, limits);
        memory(&mut out, memory_bound);
        out
    }
}

/// Escapes a label value.
fn esc(s: &str) -> String {
    s.replace('\\', "\\\\").replace('"', "\\\"")
}

/// The `# HELP` and `# TYPE` lines of one metric.
fn head(out: &mut String, name: &str, kind: &str, help: &str) {
    let _ = writeln!(out, "# HELP {name} {help}");
    let _ = writeln!(out, "# TYPE {name} {kind}");
}

fn requests(out: &mut String, m: &Inner) {
    head(
        out,
        "mcrl_http_requests_total",
        "counter",
        "HTTP requests served.",
    );
    for ((route, method, status), n) in &m.requests {
        let _ = writeln!(
            out,
            "mcrl_http_requests_total{{route=\"{}\",method=\"{}\",status=\"{status}\"}} {n}",
            esc(route),
            esc(method)
        );
    }
}

fn latency(out: &mut String, m: &Inner) {
    let name = "mcrl_http_request_duration_seconds";
    head(out, name, "histogram", "HTTP request latency.");
    for (route, h) in &m.latency {
        let r = esc(route);
        for (b, c) in BUCKETS.iter().zip(h.counts) {
            let _ = writeln!(out, "{name}_bucket{{route=\"{r}\",le=\"{b}\"}} {c}");
        }
        let _ = writeln!(
            out,
            "{name}_bucket{{route=\"{r}\",le=\"+Inf\"}} {}",
            h.count
        );
        let _ = writeln!(out, "{name}_sum{{route=\"{r}\"}} {}", h.sum);
        let _ = writeln!(out, "{name}_count{{route=\"{r}\"}} {}", h.count);
    }
}

fn index(out: &mut String, catalog: &Catalog) {
    head(
        out,
        "mcrl_index_vectors",
        "gauge",
        "Vectors loaded per model and space.",
    );
    for (id, model) in &catalog.models {
        for space in ["locomotion", "scene"] {
            let _ = writeln!(
                out,
                "mcrl_index_vectors{{model=\"{}\",space=\"{space}\"}} {}",
                esc(id),
                model.ids.len()
            );
        }
    }
    head(
        out,
        "mcrl_index_bytes",
        "gauge",
        "Bytes held by the exact index matrices.",
    );
    let bytes: usize = catalog
        .models
        .values()
        .map(|m| m.locomotion.exact.size_bytes() + m.scene.exact.size_bytes())
        .sum();
    let _ = writeln!(out, "mcrl_index_bytes {bytes}");
    head(
        out,
        "mcrl_triplets",
        "gauge",
        "Triplets whose metadata is loaded.",
    );
    let _ = writeln!(out, "mcrl_triplets {}", catalog.triplets.metas.len());
    head(
        out,
        "mcrl_index_generation",
        "gauge",
        "Catalog generation (bumped on reload).",
    );
    let _ = writeln!(out, "mcrl_index_generation {}", catalog.generation);
}

fn damage(out: &mut String, catalog: &Catalog) {
    head(
        out,
        "mcrl_damaged_logs",
        "gauge",
        "Logs with a damaged file (left out whole, or one model's embeddings of them).",
    );
    let logs: std::collections::BTreeSet<&str> =
        catalog.damaged.iter().map(|d| d.log_id.as_str()).collect();
    let _ = writeln!(out, "mcrl_damaged_logs {}", logs.len());
    head(
        out,
        "mcrl_damaged_file",
        "gauge",
        "A damaged file left out of the index (`mcrl verify` repairs it).",
    );
    for d in &catalog.damaged {
        let _ = writeln!(
            out,
            "mcrl_damaged_file{{log=\"{}\",file=\"{}\",left_out=\"{}\"}} 1",
            esc(&d.log_id),
            esc(&d.file),
            esc(&d.left_out)
        );
    }
}

fn reloads(out: &mut String, m: &Inner) {
    head(
        out,
        "mcrl_index_reloads_total",
        "counter",
        "Index reloads by outcome.",
    );
    for (outcome, n) in [("ok", m.reloads_ok), ("failed", m.reloads_failed)] {
        let _ = writeln!(out, "mcrl_index_reloads_total{{outcome=\"{outcome}\"}} {n}");
    }
}

fn gates(out: &mut String, l: &Limits) {
    head(
        out,
        "mcrl_admitted",
        "gauge",
        "Expensive requests running now, by gate.",
    );
    for (gate, g) in [
        ("sql", &l.sql),
        ("large_search", &l.large_search),
        ("download", &l.download),
    ] {
        let _ = writeln!(out, "mcrl_admitted{{gate=\"{gate}\"}} {}", g.in_use());
        let _ = writeln!(out, "mcrl_admitted_max{{gate=\"{gate}\"}} {}", g.size());
    }
}

fn memory(out: &mut String, memory_bound: usize) {
    head(
        out,
        "mcrl_memory_bound_bytes",
        "gauge",
        "What resident memory stays under (README).",
    );
    let _ = writeln!(out, "mcrl_memory_bound_bytes {memory_bound}");
    head(out, "mcrl_resident_bytes", "gauge", "Resident memory now.");
    let rss = crate::limits::rss_bytes().unwrap_or(0);
    let _ = writeln!(out, "mcrl_resident_bytes {rss}");
}
