//! The server's bounds, one at a time, on a loopback server over a small store: every SQL
//! function that can build a huge value fails at the per-value cap, the memory pool, the row,
//! byte and time limits answer clear 4xx, and full gates answer 429 with `Retry-After`.

use std::time::Duration;

use crate::common::*;
use serde_json::json;

fn sql(srv: &TestServer, q: &str) -> Resp {
    srv.post_json("/v1/sql", &json!({ "query": q }))
}

/// Each of these builds one value far over the cap (64 KiB here) unless refused.
const HUGE_VALUES: &[(&str, &str)] = &[
    ("repeat", "SELECT repeat('x', 1500000000) AS a"),
    ("repeat of a column", "SELECT repeat(triplet_id, 100000) AS a FROM triplets"),
    ("lpad", "SELECT lpad('x', 1000000000, 'yz') AS a"),
    ("rpad", "SELECT rpad(triplet_id, 100000000) AS a FROM triplets"),
    ("array_repeat", "SELECT array_repeat(1, 1000000000) AS a"),
    ("array_repeat of a list", "SELECT array_repeat(make_array(1, 2, 3), 100000) AS a"),
    ("array_resize", "SELECT array_resize(make_array(1), 100000000, 7) AS a"),
    ("range", "SELECT range(1, 10000000000) AS a"),
    ("generate_series (scalar)", "SELECT generate_series(1, 10000000000) AS a"),
    ("range of dates", "SELECT range(DATE '1970-01-01', DATE '9999-12-31', INTERVAL '1 second') AS a"),
    ("replace", "SELECT replace(repeat('a', 60000), 'a', repeat('b', 60000)) AS a"),
    ("regexp_replace", "SELECT regexp_replace(repeat('ab', 30000), '', 'xyzxyz', 'g') AS a"),
    ("concat", "SELECT concat(repeat('x', 40000), repeat('y', 40000)) AS a"),
    ("concat_ws", "SELECT concat_ws(repeat('-', 30000), 'a', 'b', 'c', 'd') AS a"),
    ("|| doubling", "WITH RECURSIVE t(s, n) AS (SELECT 'x', 1 UNION ALL SELECT s || s, n + 1 FROM t WHERE n < 64) SELECT max(length(s)) FROM t"),
    ("|| of CTE literals", "WITH a AS (SELECT repeat('x', 30000) AS s), b AS (SELECT s || s || s AS s FROM a) SELECT length(s) FROM b"),
    ("array || array", "WITH a AS (SELECT array_repeat(1, 5000) AS l), b AS (SELECT l || l || l || l AS l FROM a) SELECT cardinality(l) FROM b"),
    ("array_to_string", "SELECT array_to_string(array_repeat(1, 6000), repeat(',', 100)) AS a"),
    ("string_agg", "SELECT string_agg(repeat('x', 1000), ',') AS s FROM generate_series(1, 100000)"),
    ("string_agg grouped", "SELECT value % 2 AS g, string_agg(CAST(value AS VARCHAR), ',') AS s FROM generate_series(1, 1000000) GROUP BY 1"),
    ("array_agg", "SELECT array_agg(value) AS v FROM generate_series(1, 3000000)"),
    ("array_agg grouped", "SELECT value % 3 AS g, array_agg(value) AS v FROM generate_series(1, 3000000) GROUP BY 1"),
];

/// Window functions that would copy one value into every row of a partition.
const WINDOW_BROADCASTS: &[&str] = &[
    "SELECT array_agg(value) OVER (ORDER BY value) AS v FROM generate_series(1, 20000)",
    "SELECT string_agg(CAST(value AS VARCHAR), ',') OVER () AS v FROM generate_series(1, 20000)",
    "SELECT first_value(CASE WHEN value = 1 THEN repeat('x', 60000) ELSE '' END) OVER (ORDER BY value) FROM generate_series(1, 1000000)",
    "SELECT last_value(triplet_id) OVER () FROM triplets",
];

/// A server config with a 64 KiB value cap over a fresh store (kept alive by the `TempDir`).
fn limited() -> (tempfile::TempDir, mcrl_api::ServeConfig) {
    let (dir, _) = store();
    let mut cfg = config(dir.path());
    cfg.sql_value_bytes = 64 * 1024;
    cfg.sql_timeout = Duration::from_secs(25);
    (dir, cfg)
}

#[test]
fn every_growing_function_fails_cleanly_at_the_value_cap() {
    let (_dir, cfg) = limited();
    let srv = TestServer::start(cfg);
    for (what, q) in HUGE_VALUES {
        let t = std::time::Instant::now();
        let r = sql(&srv, q);
        eprintln!("{:>7.3} s  {what}", t.elapsed().as_secs_f64());
        assert_eq!(r.status, 422, "{what}: {}", r.text());
        assert_eq!(
            r.json()["code"],
            json!("value_too_large"),
            "{what}: {}",
            r.text()
        );
        assert!(
            r.text().contains("--sql-max-value-kb"),
            "{what}: the error says which limit: {}",
            r.text()
        );
    }
    for q in WINDOW_BROADCASTS {
        let r = sql(&srv, q);
        assert_eq!(r.error(403), "forbidden_sql", "{q}");
        assert!(r.text().contains("lag and lead"), "{}", r.text());
    }
    let r = sql(
        &srv,
        &format!(
            "SELECT lag(triplet_id, 1, '{}') OVER (ORDER BY triplet_id) FROM triplets",
            "d".repeat(5000)
        ),
    );
    assert_eq!(r.error(422), "value_too_large");
    // Window functions with fixed-width results, and lag/lead of strings, are fine.
    for q in [
        "SELECT triplet_id, lag(triplet_id) OVER (PARTITION BY log_id ORDER BY window_index) AS prev FROM triplets",
        "SELECT triplet_id, row_number() OVER (ORDER BY speed_mean) AS r, avg(speed_mean) OVER () AS m FROM triplets",
    ] {
        assert_eq!(sql(&srv, q).status, 200, "{q}: {}", sql(&srv, q).text());
    }
    // The same functions well under the cap work, and `||` keeps SQL's NULL semantics.
    for q in [
        "SELECT repeat('ab', 1000) AS a",
        "SELECT lpad('7', 5, '0') AS a",
        "SELECT array_repeat(1, 100) AS a",
        "SELECT range(1, 1000) AS a",
        "SELECT replace(triplet_id, ':', '/') AS a FROM triplets",
        "SELECT regexp_replace('aaa', 'a', 'bb', 'g') AS a",
        "SELECT concat(triplet_id, '-', log_id) AS a FROM triplets",
        "SELECT string_agg(triplet_id, ',') AS s FROM triplets",
        "SELECT log_id, array_agg(window_index) AS w FROM triplets GROUP BY log_id",
        "SELECT range(DATE '2021-01-01', DATE '2021-12-31', INTERVAL '1 day') AS d",
    ] {
        let r = sql(&srv, q);
        assert_eq!(r.status, 200, "{q}: {}", r.text());
    }
    let r = sql(
        &srv,
        "SELECT 'a' || 'b' AS s, 'a' || NULL AS n, 'x' || 1 AS m",
    );
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(
        r.json()["rows"][0],
        json!({"s": "ab", "m": "x1"}),
        "{}",
        r.text()
    );
    let r = sql(&srv, "SELECT make_array(1, 2) || make_array(3) AS l");
    assert_eq!(r.json()["rows"][0]["l"], json!([1, 2, 3]), "{}", r.text());
    // A big literal in the query itself.
    let big = "x".repeat(100_000);
    let r = sql(&srv, &format!("SELECT '{big}' AS a"));
    assert_eq!(r.error(422), "value_too_large");
}

#[test]
fn memory_pool_row_and_byte_caps_answer_clear_422s() {
    let (_dir, mut cfg) = limited();
    cfg.sql_memory_bytes = 32 << 20;
    cfg.sql_spill_bytes = 0;
    cfg.sql_max_bytes = 256 * 1024;
    cfg.sql_row_limit = 10_000;
    let srv = TestServer::start(cfg);
    // A hash join whose build side cannot fit and cannot spill.
    let r = sql(
        &srv,
        "SELECT count(*) FROM generate_series(1, 5000000) a JOIN generate_series(1, 5000000) b ON a.value = b.value",
    );
    assert_eq!(r.error(422), "sql_memory_limit");
    assert!(r.text().contains("--sql-memory-mb"), "{}", r.text());
    // A sort that would have to spill, with spilling off.
    let r = sql(
        &srv,
        "SELECT value FROM generate_series(1, 2000000) ORDER BY value DESC LIMIT 5",
    );
    // TopK keeps 5 rows: that is fine. A full sort is not.
    assert_eq!(r.status, 200, "{}", r.text());
    let r = sql(
        &srv,
        "SELECT count(*) FROM (SELECT value FROM generate_series(1, 6000000) ORDER BY value DESC) t",
    );
    assert!(
        r.status == 200 || r.json()["code"] == json!("sql_memory_limit"),
        "{}",
        r.text()
    );
    // Results: over the byte cap (JSON and Arrow), over the row cap.
    let r = sql(
        &srv,
        "SELECT value, repeat('x', 100) AS pad FROM generate_series(1, 50000)",
    );
    assert_eq!(r.error(422), "result_too_large");
    assert!(r.text().contains("--sql-max-bytes"), "{}", r.text());
    let r = srv.post_json(
        "/v1/sql",
        &json!({"query": "SELECT value, repeat('x', 100) AS pad FROM generate_series(1, 50000)", "format": "arrow"}),
    );
    assert_eq!(r.error(422), "result_too_large");
    let r = sql(&srv, "SELECT value FROM generate_series(1, 10001)");
    assert_eq!(r.error(422), "row_limit_exceeded");
    // Under every cap: a full answer.
    let r = sql(&srv, "SELECT value FROM generate_series(1, 1000)");
    assert_eq!(r.status, 200);
    assert_eq!(r.json()["row_count"], json!(1000));
    assert_eq!(r.header("x-row-count"), Some("1000"));
}

#[test]
fn the_time_limit_covers_planning_and_encoding_too() {
    let (_dir, mut cfg) = limited();
    cfg.sql_timeout = Duration::from_millis(300);
    let srv = TestServer::start(cfg);
    let r = sql(
        &srv,
        "SELECT count(*) FROM generate_series(1, 3000) a, generate_series(1, 3000) b, generate_series(1, 3000) c",
    );
    assert_eq!(r.error(408), "sql_timeout");
    // The server is fine, and quick queries still run.
    assert_eq!(sql(&srv, "SELECT 1 AS one").status, 200);
    assert_eq!(srv.get("/healthz").status, 200);
}

#[test]
fn full_gates_answer_429_with_retry_after() {
    let (_dir, mut cfg) = limited();
    cfg.sql_concurrency = 1;
    cfg.sql_timeout = Duration::from_secs(2);
    let srv = TestServer::start(cfg);
    let addr = srv.addr;
    let slow = std::thread::spawn(move || {
        let body = serde_json::to_vec(&json!({"query": "SELECT count(*) FROM generate_series(1, 3000) a, generate_series(1, 3000) b, generate_series(1, 3000) c"})).expect("json");
        request(
            addr,
            "POST",
            "/v1/sql",
            &[("Content-Type", "application/json")],
            Some(&body),
        )
    });
    // Wait until the slow query holds the only permit (the gauge says so), then knock.
    let mut busy = None;
    for _ in 0..500 {
        if srv
            .get("/metrics")
            .text()
            .contains("mcrl_admitted{gate=\"sql\"} 1")
        {
            busy = Some(sql(&srv, "SELECT 1 AS one"));
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    let r = busy.expect("the slow query was admitted");
    assert_eq!(r.error(429), "busy");
    assert_eq!(r.header("retry-after"), Some("1"));
    assert!(r.text().contains("--sql-concurrency"), "{}", r.text());
    // Health and searches do not wait behind SQL.
    assert_eq!(srv.get("/healthz").status, 200);
    assert_eq!(srv.get("/v1/models").status, 200);
    assert_eq!(slow.join().expect("slow").error(408), "sql_timeout");
    // The cancelled query gives its permit back once it has stopped; then SQL is admitted again.
    for _ in 0..1000 {
        if srv
            .get("/metrics")
            .text()
            .contains("mcrl_admitted{gate=\"sql\"} 0")
        {
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    assert_eq!(sql(&srv, "SELECT 1 AS one").status, 200);
}
