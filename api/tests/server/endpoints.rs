//! End-to-end tests: the real server on a loopback port over a store written by the test;
//! every endpoint, and every kind of bad input answering a JSON 4xx.

use std::time::{Duration, Instant};

use crate::common::*;
use mcrl_api::IndexKind;
use serde_json::json;

#[test]
fn search_both_directions_by_id_finds_the_true_pair() {
    let (dir, fx) = store();
    let srv = TestServer::start(config(dir.path()));
    for (i, (id, log, split)) in fx.triplets.iter().enumerate().step_by(5) {
        for path in ["/v1/search/scenes", "/v1/search/locomotion"] {
            let r = srv.post_json(path, &json!({ "triplet_id": id, "k": 5 }));
            assert_eq!(r.status, 200, "{}", r.text());
            let j = r.json();
            let res = j["results"].as_array().expect("results");
            assert_eq!(res.len(), 5);
            assert_eq!(res[0]["triplet_id"], json!(id), "query {i} via {path}");
            assert_eq!(res[0]["is_query"], json!(true));
            assert_eq!(res[0]["rank"], json!(1));
            assert_eq!(res[0]["log_id"], json!(log));
            assert_eq!(res[0]["split"], json!(split));
            assert!(res[1]["is_query"] == json!(false));
            let scores: Vec<f64> = res
                .iter()
                .map(|r| r["score"].as_f64().expect("score"))
                .collect();
            assert!(scores.windows(2).all(|w| w[0] >= w[1]), "{scores:?}");
            assert!(scores[0] > 0.9 && scores[0] <= 1.0001);
            assert!(res[0]["summary"]["speed_mean"].is_number());
            assert!(res[0]["t_start_ns"].is_number() && res[0]["time_s"].is_number());
            assert_eq!(j["model"], json!("m1"));
        }
    }
    // Default k is 10.
    let r = srv.post_json(
        "/v1/search/scenes",
        &json!({ "triplet_id": fx.triplets[0].0 }),
    );
    assert_eq!(r.json()["results"].as_array().map(Vec::len), Some(10));
    // k larger than the store: everything.
    let r = srv.post_json(
        "/v1/search/scenes",
        &json!({ "triplet_id": fx.triplets[0].0, "k": 1000 }),
    );
    assert_eq!(
        r.json()["results"].as_array().map(Vec::len),
        Some(fx.triplets.len())
    );
    drop(srv);
}

#[test]
fn search_by_embedding_and_filters() {
    let (dir, fx) = store();
    let srv = TestServer::start(config(dir.path()));
    let target = 15;
    // A raw locomotion embedding (scaled: the server normalises) finds its scene.
    let q: Vec<f32> = fx.locomotion[target].iter().map(|x| x * 3.0).collect();
    let r = srv.post_json("/v1/search/scenes", &json!({ "embedding": q, "k": 3 }));
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(
        r.json()["results"][0]["triplet_id"],
        json!(fx.triplets[target].0)
    );
    assert_eq!(r.json()["results"][0]["is_query"], json!(false));
    let r = srv.post_json(
        "/v1/search/locomotion",
        &json!({ "embedding": fx.scene[target], "k": 3, "model": "m1" }),
    );
    assert_eq!(
        r.json()["results"][0]["triplet_id"],
        json!(fx.triplets[target].0)
    );

    // Split filter: only test-split results; the train query's own pair is excluded.
    let r = srv.post_json(
        "/v1/search/scenes",
        &json!({ "triplet_id": fx.triplets[0].0, "k": 50, "split": "test" }),
    );
    let res = r.json()["results"].as_array().cloned().expect("results");
    assert_eq!(res.len(), PER_LOG);
    assert!(res.iter().all(|x| x["split"] == json!("test")));
    // Log filter, as a list.
    let r = srv.post_json(
        "/v1/search/scenes",
        &json!({ "triplet_id": fx.triplets[0].0, "k": 50, "log": [LOGS[0].0], "split": ["train", "test"] }),
    );
    let res = r.json()["results"].as_array().cloned().expect("results");
    assert_eq!(res.len(), PER_LOG);
    assert!(res.iter().all(|x| x["log_id"] == json!(LOGS[0].0)));
    // A filter nothing matches: an empty list, not an error.
    let r = srv.post_json(
        "/v1/search/scenes",
        &json!({ "triplet_id": fx.triplets[0].0, "split": "nope" }),
    );
    assert_eq!(r.status, 200);
    assert_eq!(r.json()["results"], json!([]));
}

#[test]
fn bad_search_input_is_a_clear_4xx() {
    let (dir, fx) = store();
    let mut cfg = config(dir.path());
    cfg.max_body_bytes = 64 * 1024;
    let srv = TestServer::start(cfg);
    let id = fx.triplets[0].0.clone();
    let post = |body: &str| {
        request(
            srv.addr,
            "POST",
            "/v1/search/scenes",
            &[("Content-Type", "application/json")],
            Some(body.as_bytes()),
        )
    };
    assert_eq!(post("{not json").error(400), "malformed_json");
    assert_eq!(post("").error(400), "malformed_json");
    assert_eq!(
        post(&format!(r#"{{"triplet_id": "{id}", "k": NaN}}"#)).error(400),
        "malformed_json"
    );
    assert_eq!(
        post(r#"{"embedding": [NaN, 1]}"#).error(400),
        "malformed_json"
    );
    assert_eq!(post(r#"{"triplet_id": 5}"#).error(422), "invalid_body");
    assert_eq!(post(r#"{"tripletid": "x"}"#).error(422), "invalid_body");
    assert_eq!(
        post(&format!(r#"{{"triplet_id": "{id}", "k": "ten"}}"#)).error(422),
        "invalid_body"
    );
    assert_eq!(
        post(&format!(r#"{{"triplet_id": "{id}", "k": 2.5}}"#)).error(422),
        "invalid_body"
    );
    // No content type.
    let r = request(
        srv.addr,
        "POST",
        "/v1/search/scenes",
        &[],
        Some(br#"{"triplet_id":"x"}"#),
    );
    assert_eq!(r.error(415), "unsupported_media_type");

    for k in [0i64, -1, 1001, 1 << 40] {
        let r = srv.post_json("/v1/search/scenes", &json!({ "triplet_id": id, "k": k }));
        assert_eq!(r.error(400), "bad_request", "k = {k}");
        assert!(r.json()["error"]
            .as_str()
            .is_some_and(|e| e.contains("k must be")));
    }
    // Wrong dimensions, non-finite (1e39 overflows f32), zero vector.
    let r = srv.post_json(
        "/v1/search/scenes",
        &json!({ "embedding": [0.1, 0.2, 0.3] }),
    );
    assert!(r.json()["error"]
        .as_str()
        .is_some_and(|e| e.contains("128")));
    r.error(400);
    let mut big = vec![0.0f64; DIM];
    big[3] = 1e39;
    srv.post_json("/v1/search/scenes", &json!({ "embedding": big }))
        .error(400);
    srv.post_json("/v1/search/scenes", &json!({ "embedding": vec![0.0; DIM] }))
        .error(400);
    // Zero or several query kinds; a kind that belongs to the other direction.
    srv.post_json("/v1/search/scenes", &json!({ "k": 3 }))
        .error(400);
    srv.post_json(
        "/v1/search/scenes",
        &json!({ "triplet_id": id, "embedding": vec![0.1; DIM] }),
    )
    .error(400);
    srv.post_json(
        "/v1/search/scenes",
        &json!({ "image": "AAAA", "action": [] }),
    )
    .error(400);
    srv.post_json(
        "/v1/search/locomotion",
        &json!({ "state": vec![0.0; 6000] }),
    )
    .error(400);
    // Unknown ids and models.
    let r = srv.post_json("/v1/search/scenes", &json!({ "triplet_id": "nope:0" }));
    assert_eq!(r.error(404), "not_found");
    let r = srv.post_json(
        "/v1/search/locomotion",
        &json!({ "triplet_id": id, "model": "zz" }),
    );
    assert!(r.json()["error"].as_str().is_some_and(|e| e.contains("m1")));
    r.error(404);
    // Raw windows: wrong shape is 400; right shape needs the torch build (501).
    srv.post_json("/v1/search/scenes", &json!({ "state": vec![0.0; 100] }))
        .error(400);
    srv.post_json(
        "/v1/search/scenes",
        &json!({ "state": vec![vec![0.0; 24]; 240] }),
    )
    .error(400);
    let r = srv.post_json(
        "/v1/search/scenes",
        &json!({ "state": vec![vec![0.1; 25]; 240] }),
    );
    if r.status == 501 {
        assert_eq!(r.error(501), "not_implemented");
        assert!(r.text().contains("--features torch"), "{}", r.text());
    }
    srv.post_json(
        "/v1/search/locomotion",
        &json!({ "image": "!!", "action": vec![0.0; 480] }),
    )
    .error(400);
    srv.post_json(
        "/v1/search/locomotion",
        &json!({ "image": "/9j/", "action": vec![0.0; 3] }),
    )
    .error(400);
    let r = srv.post_json(
        "/v1/search/locomotion",
        &json!({ "image": "/9j/", "action": vec![0.0; 480] }),
    );
    if r.status == 501 {
        assert!(r.text().contains("--features torch"));
    }
    // Oversized body.
    let huge = format!(
        r#"{{"embedding": [{}]}}"#,
        vec!["0.123456789"; 10_000].join(",")
    );
    assert!(huge.len() > 64 * 1024);
    assert_eq!(post(&huge).error(413), "body_too_large");
    // The server is still fine.
    assert_eq!(srv.get("/healthz").status, 200);
}

#[test]
fn triplets_images_models_health_metrics_openapi() {
    let (dir, fx) = store();
    let srv = TestServer::start(config(dir.path()));
    let id = &fx.triplets[3].0;
    let r = srv.get(&format!("/v1/triplets/{id}"));
    assert_eq!(r.status, 200, "{}", r.text());
    let j = r.json();
    assert_eq!(j["triplet_id"], json!(id));
    assert_eq!(j["split"], json!("train"));
    assert_eq!(j["models"], json!(["m1"]));
    let ch = &j["window"]["channels"];
    assert_eq!(ch.as_object().map(|o| o.len()), Some(27));
    for name in [
        "accel_x",
        "accel_y",
        "accel_z",
        "throttle_cmd",
        "steer_cmd",
        "rpm_rr",
    ] {
        assert_eq!(ch[name].as_array().map(Vec::len), Some(240), "{name}");
    }
    assert!((ch["accel_z"][0].as_f64().expect("num") - 9.8).abs() < 1e-3);
    assert_eq!(ch["throttle_cmd"][10], json!(0.5));
    assert_eq!(j["window"]["t_ns"].as_array().map(Vec::len), Some(240));
    srv.get("/v1/triplets/nope:1").error(404);
    srv.get("/v1/triplets/nope:1/image").error(404);

    // Image with caching headers.
    let r = srv.get(j["image_url"].as_str().expect("url"));
    assert_eq!(r.status, 200);
    assert_eq!(r.header("content-type"), Some("image/jpeg"));
    assert!(r.body.starts_with(&[0xFF, 0xD8]));
    assert!(r
        .header("cache-control")
        .is_some_and(|c| c.contains("max-age")));
    let etag = r.header("etag").expect("etag").to_string();
    let r2 = request(
        srv.addr,
        "GET",
        &format!("/v1/triplets/{id}/image"),
        &[("If-None-Match", &etag)],
        None,
    );
    assert_eq!(r2.status, 304);
    assert!(r2.body.is_empty());

    // List.
    let r = srv.get("/v1/triplets?split=test&limit=5");
    assert_eq!(r.json()["total"], json!(PER_LOG));
    assert_eq!(r.json()["triplets"].as_array().map(Vec::len), Some(5));
    srv.get("/v1/triplets?limit=0").error(400);
    srv.get("/v1/triplets?limit=abc").error(400);
    srv.get("/v1/triplets?bogus=1").error(400);

    let r = srv.get("/v1/models");
    let m = &r.json()["models"][0];
    assert_eq!(m["id"], json!("m1"));
    assert_eq!(m["rows"], json!(fx.triplets.len()));
    assert_eq!(m["dim"], json!(128));
    assert_eq!(m["default"], json!(true));
    assert_eq!(m["has_vision"], json!(true));

    let h = srv.get("/healthz").json();
    assert_eq!(h["status"], json!("ok"));
    assert_eq!(h["triplets"], json!(fx.triplets.len()));

    let r = srv.get("/metrics");
    assert!(r
        .header("content-type")
        .is_some_and(|c| c.starts_with("text/plain")));
    let text = r.text();
    assert!(
        text.contains(
            "mcrl_http_requests_total{route=\"/v1/models\",method=\"GET\",status=\"200\"} 1"
        ),
        "{text}"
    );
    assert!(text.contains("mcrl_http_request_duration_seconds_bucket{route=\"/v1/triplets/{id}\""));
    assert!(text.contains(&format!(
        "mcrl_index_vectors{{model=\"m1\",space=\"scene\"}} {}",
        fx.triplets.len()
    )));

    // OpenAPI (3.1, as utoipa derives it) documents every route the server has.
    let spec = srv.get("/v1/openapi.json").json();
    assert_eq!(spec["openapi"], json!("3.1.0"));
    for p in [
        "/v1/search/scenes",
        "/v1/search/locomotion",
        "/v1/triplets",
        "/v1/triplets/{id}",
        "/v1/triplets/{id}/image",
        "/v1/models",
        "/v1/sql",
        "/v1/admin/reload",
        "/healthz",
        "/metrics",
        "/v1/openapi.json",
        "/",
    ] {
        assert!(
            spec["paths"][p].is_object(),
            "{p} missing from openapi.json"
        );
    }
    // The page.
    let r = srv.get("/");
    assert!(r
        .header("content-type")
        .is_some_and(|c| c.starts_with("text/html")));
    assert!(r.text().contains("id=\"scenes\""));
    // Unknown routes and methods are JSON errors too.
    assert_eq!(srv.get("/v2/nothing").error(404), "not_found");
    assert_eq!(
        srv.get("/v1/search/scenes").error(405),
        "method_not_allowed"
    );
    let r = srv.post_json("/healthz", &json!({}));
    assert_eq!(r.error(405), "method_not_allowed");
    assert!(r.header("allow").is_some_and(|a| a.contains("GET")));
}

#[test]
fn sql_reads_and_refuses_writes() {
    let (dir, _fx) = store();
    let mut cfg = config(dir.path());
    cfg.sql_row_limit = 20;
    cfg.sql_timeout = Duration::from_secs(20);
    let srv = TestServer::start(cfg);
    let sql = |q: &str| srv.post_json("/v1/sql", &json!({ "query": q }));

    let r = sql("SELECT split, count(*) AS n FROM triplets GROUP BY split ORDER BY split");
    assert_eq!(r.status, 200, "{}", r.text());
    let j = r.json();
    assert_eq!(j["row_count"], json!(2));
    assert_eq!(
        j["rows"],
        json!([{"split": "test", "n": PER_LOG}, {"split": "train", "n": PER_LOG}])
    );
    assert_eq!(j["columns"][0]["name"], json!("split"));
    let r = sql("SELECT t.log_id, count(*) AS n FROM triplets t JOIN embeddings e ON t.triplet_id = e.triplet_id WHERE e.model = 'm1' GROUP BY t.log_id ORDER BY 1");
    assert_eq!(r.json()["rows"][0]["n"], json!(PER_LOG), "{}", r.text());
    let r = sql("WITH x AS (SELECT speed_mean FROM triplets) SELECT max(speed_mean) AS m FROM x");
    assert_eq!(r.status, 200, "{}", r.text());
    let r = sql("SELECT * FROM triplets WHERE 1 = 0");
    assert_eq!(r.json()["row_count"], json!(0));
    assert_eq!(r.json()["rows"], json!([]));

    // Arrow IPC, by format and by Accept.
    let body = serde_json::to_vec(&json!({ "query": "SELECT triplet_id FROM triplets WHERE split = 'test'", "format": "arrow" })).expect("json");
    let r = request(
        srv.addr,
        "POST",
        "/v1/sql",
        &[("Content-Type", "application/json")],
        Some(&body),
    );
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(
        r.header("content-type"),
        Some("application/vnd.apache.arrow.stream")
    );
    let reader =
        arrow::ipc::reader::StreamReader::try_new(std::io::Cursor::new(r.body), None).expect("ipc");
    let n: usize = reader.map(|b| b.expect("batch").num_rows()).sum();
    assert_eq!(n, PER_LOG);
    let body = serde_json::to_vec(&json!({ "query": "SELECT 1 AS one" })).expect("json");
    let r = request(
        srv.addr,
        "POST",
        "/v1/sql",
        &[
            ("Content-Type", "application/json"),
            ("Accept", "application/vnd.apache.arrow.stream"),
        ],
        Some(&body),
    );
    assert_eq!(r.status, 200);
    assert_eq!(
        r.header("content-type"),
        Some("application/vnd.apache.arrow.stream")
    );
    let r = srv.post_json("/v1/sql", &json!({ "query": "SELECT 1", "format": "xml" }));
    assert_eq!(r.error(422), "invalid_body");

    // Refused statements.
    for q in [
        "DROP TABLE triplets",
        "CREATE TABLE x AS SELECT 1",
        "CREATE EXTERNAL TABLE x STORED AS PARQUET LOCATION '/etc/'",
        "INSERT INTO triplets SELECT * FROM triplets",
        "COPY (SELECT 1) TO '/tmp/mcrl-should-not-exist.csv'",
        "SET datafusion.execution.batch_size = 1",
        "SELECT 1; SELECT 2",
        "SELECT * FROM read_parquet('/etc/passwd')",
        "SELECT 1 INTO t2",
        "EXPLAIN SELECT 1",
    ] {
        let r = sql(q);
        assert_eq!(r.error(403), "forbidden_sql", "{q}");
    }
    assert!(!std::path::Path::new("/tmp/mcrl-should-not-exist.csv").exists());
    // Errors of the query itself.
    assert_eq!(sql("SELEC 1").error(400), "sql_error");
    assert_eq!(sql("SELECT * FROM nope").error(400), "sql_error");
    assert_eq!(sql("SELECT nocolumn FROM triplets").error(400), "sql_error");
    assert_eq!(sql("SELECT * FROM '/etc/passwd'").status / 100, 4);
    sql("").error(400);
    srv.post_json("/v1/sql", &json!({ "q": "SELECT 1" }))
        .error(422);
    // Row limit (20) with a clear error.
    let r = sql("SELECT triplet_id FROM triplets");
    assert_eq!(r.error(422), "row_limit_exceeded");
    assert!(r.text().contains("20"));
    assert_eq!(sql("SELECT triplet_id FROM triplets LIMIT 20").status, 200);
}

#[test]
fn sql_time_limit() {
    let (dir, _fx) = store();
    let mut cfg = config(dir.path());
    cfg.sql_timeout = Duration::from_millis(200);
    let srv = TestServer::start(cfg);
    let r = srv.post_json(
        "/v1/sql",
        &json!({ "query": "SELECT sum(a.value * b.value + c.value) AS s FROM generate_series(1, 3000) a, generate_series(1, 3000) b, generate_series(1, 3000) c" }),
    );
    assert_eq!(r.error(408), "sql_timeout");
    assert_eq!(srv.get("/healthz").status, 200);
}

#[test]
fn bearer_token_protects_everything_but_healthz() {
    let (dir, fx) = store();
    let mut cfg = config(dir.path());
    cfg.token = Some("s3cret".into());
    let srv = TestServer::start(cfg);
    assert_eq!(srv.get("/healthz").status, 200);
    for p in [
        "/v1/models",
        "/metrics",
        "/",
        "/v1/openapi.json",
        "/v1/triplets",
    ] {
        let r = srv.get(p);
        assert_eq!(r.error(401), "unauthorized", "{p}");
        assert_eq!(r.header("www-authenticate"), Some("Bearer"));
    }
    srv.post_json(
        "/v1/search/scenes",
        &json!({ "triplet_id": fx.triplets[0].0 }),
    )
    .error(401);
    let auth = |v: &str| request(srv.addr, "GET", "/v1/models", &[("Authorization", v)], None);
    assert_eq!(auth("Bearer wrong").status, 401);
    assert_eq!(auth("Basic s3cret").status, 401);
    assert_eq!(auth("Bearer s3cret").status, 200);
    let body = serde_json::to_vec(&json!({ "triplet_id": fx.triplets[0].0 })).expect("json");
    let r = request(
        srv.addr,
        "POST",
        "/v1/search/scenes",
        &[
            ("Authorization", "Bearer s3cret"),
            ("Content-Type", "application/json"),
        ],
        Some(&body),
    );
    assert_eq!(r.status, 200);
    // Browser flow: /?token= sets a cookie that later requests carry.
    let r = srv.get("/?token=s3cret");
    assert_eq!(r.status, 200);
    let cookie = r
        .header("set-cookie")
        .expect("cookie")
        .split(';')
        .next()
        .expect("kv")
        .to_string();
    assert_eq!(srv.get("/?token=nope").status, 401);
    let r = request(srv.addr, "GET", "/v1/models", &[("Cookie", &cookie)], None);
    assert_eq!(r.status, 200);
    let r = request(
        srv.addr,
        "GET",
        "/v1/models",
        &[("Cookie", "mcrl_token=bad")],
        None,
    );
    assert_eq!(r.status, 401);
}

#[test]
fn reload_on_change_and_by_admin_endpoint() {
    let (dir, fx) = store();
    let mut cfg = config(dir.path());
    cfg.reload_interval = Some(Duration::from_millis(200));
    let srv = TestServer::start(cfg);
    let models = |srv: &TestServer| -> Vec<String> {
        srv.get("/v1/models").json()["models"]
            .as_array()
            .expect("models")
            .iter()
            .map(|m| m["id"].as_str().expect("id").to_string())
            .collect()
    };
    assert_eq!(models(&srv), vec!["m1"]);

    // Searches keep answering while the index is swapped under them.
    let addr = srv.addr;
    let id = fx.triplets[0].0.clone();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let s2 = stop.clone();
    let searcher = std::thread::spawn(move || {
        let body =
            serde_json::to_vec(&json!({ "triplet_id": id, "k": 3, "model": "m1" })).expect("json");
        let mut n = 0;
        while !s2.load(std::sync::atomic::Ordering::Relaxed) {
            let r = request(
                addr,
                "POST",
                "/v1/search/scenes",
                &[("Content-Type", "application/json")],
                Some(&body),
            );
            assert_eq!(r.status, 200, "{}", r.text());
            assert_eq!(r.json()["results"][0]["triplet_id"], json!(id));
            n += 1;
        }
        n
    });

    // A new model folder is picked up by the poller (tolerant reader: List<Float32>, no vision).
    write_embeddings(dir.path(), "m2", &fx, false);
    let t0 = Instant::now();
    while !models(&srv).contains(&"m2".to_string()) {
        assert!(t0.elapsed() < Duration::from_secs(20), "m2 not picked up");
        std::thread::sleep(Duration::from_millis(100));
    }
    let m2 = srv.get("/v1/models").json()["models"]
        .as_array()
        .and_then(|a| a.iter().find(|m| m["id"] == json!("m2")).cloned())
        .expect("m2");
    assert_eq!(m2["has_vision"], json!(false));
    let r = srv.post_json(
        "/v1/search/scenes",
        &json!({ "triplet_id": fx.triplets[4].0, "model": "m2", "k": 2 }),
    );
    assert_eq!(
        r.json()["results"][0]["triplet_id"],
        json!(fx.triplets[4].0)
    );

    // The admin endpoint reloads at once.
    write_embeddings(dir.path(), "m3", &fx, true);
    let r = srv.post_json("/v1/admin/reload", &json!({}));
    assert_eq!(r.status, 200, "{}", r.text());
    assert!(r.json()["models"]
        .as_array()
        .is_some_and(|m| m.contains(&json!("m3"))));
    for _ in 0..3 {
        assert_eq!(srv.post_json("/v1/admin/reload", &json!({})).status, 200);
    }
    // A broken file is left out of the index and reported; the rest of m3 stays.
    let broken = mcrl_store::Store::at(dir.path())
        .embeddings_log_dir("m3", LOGS[0].0)
        .join(mcrl_store::part_file_name(1));
    std::fs::write(&broken, b"not parquet").expect("write");
    let r = srv.post_json("/v1/admin/reload", &json!({}));
    assert_eq!(r.status, 200, "{}", r.text());
    let h = srv.get("/healthz").json();
    assert_eq!(h["status"], json!("degraded"), "{h}");
    assert_eq!(
        h["damaged"][0]["left_out"],
        json!("embeddings of m3"),
        "{h}"
    );
    assert!(h["damaged"][0]["file"]
        .as_str()
        .is_some_and(|f| f.ends_with(&format!("log={}/part-1.parquet", LOGS[0].0))));
    std::fs::remove_file(&broken).expect("remove");
    // A reload that cannot build the index fails, and the current index stays in service
    // (here: a file of the layout before per-log embeddings).
    std::fs::write(
        mcrl_store::Store::at(dir.path())
            .embeddings_dir("m3")
            .join("part-0.parquet"),
        b"old layout",
    )
    .expect("write");
    let r = srv.post_json("/v1/admin/reload", &json!({}));
    assert_eq!(r.error(503), "unavailable");
    assert!(models(&srv).contains(&"m3".to_string()));
    assert_eq!(srv.get("/healthz").json()["status"], json!("degraded"));
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let n = searcher.join().expect("searcher");
    assert!(n > 0);
    let text = srv.get("/metrics").text();
    assert!(text.contains("mcrl_index_reloads_total{outcome=\"failed\"}"));
    srv.stop().expect("graceful stop");
}

#[test]
fn embeddings_without_triplets_and_hnsw_index() {
    let (dir, mut fx) = store();
    // An extra embedding row whose triplet is not in the store.
    fx.triplets
        .push(("ghost_log:0".into(), "ghost_log".into(), "test".into()));
    let mut v = vec![0f32; DIM];
    v[0] = 1.0;
    fx.locomotion.push(v.clone());
    fx.scene.push(v.clone());
    write_embeddings(dir.path(), "m1", &fx, true);
    let mut cfg = config(dir.path());
    cfg.index = IndexKind::Hnsw;
    cfg.default_model = Some("m1".into());
    let srv = TestServer::start(cfg);
    let r = srv.post_json(
        "/v1/search/scenes",
        &json!({ "triplet_id": "ghost_log:0", "k": 2 }),
    );
    assert_eq!(r.status, 200, "{}", r.text());
    let top = &r.json()["results"][0];
    assert_eq!(top["triplet_id"], json!("ghost_log:0"));
    assert_eq!(top["log_id"], json!("ghost_log"));
    assert_eq!(top["split"], json!(null));
    // HNSW serves the search and still finds true pairs; filters fall back to exact.
    assert_eq!(
        srv.get("/v1/models").json()["models"][0]["index"],
        json!("hnsw")
    );
    for (id, _, _) in fx.triplets.iter().take(PER_LOG * 2).step_by(3) {
        let r = srv.post_json(
            "/v1/search/locomotion",
            &json!({ "triplet_id": id, "k": 3 }),
        );
        assert_eq!(r.json()["results"][0]["triplet_id"], json!(id));
    }
    let r = srv.post_json(
        "/v1/search/scenes",
        &json!({ "triplet_id": fx.triplets[0].0, "k": 5, "log": LOGS[1].0 }),
    );
    assert_eq!(r.json()["results"].as_array().map(Vec::len), Some(5));
    // Search by a triplet whose image the server can serve even though the store lacks one:
    srv.get("/v1/triplets/ghost_log:0").error(404);
}

#[test]
fn startup_errors_are_reported() {
    let mut cfg = mcrl_api::ServeConfig::new("/nonexistent/mcrl-store");
    cfg.addr = "127.0.0.1:0".parse().expect("addr");
    let rt = tokio::runtime::Runtime::new().expect("rt");
    let err = rt.block_on(mcrl_api::bind(cfg)).err().expect("must fail");
    assert!(err.to_string().contains("not a folder"));
    // An empty store serves, with clear 404s for searches.
    let dir = tempfile::tempdir().expect("tmp");
    let srv = TestServer::start(config(dir.path()));
    assert_eq!(srv.get("/healthz").json()["models"], json!(0));
    let r = srv.post_json("/v1/search/scenes", &json!({ "triplet_id": "a:0" }));
    assert_eq!(r.error(404), "not_found");
    assert_eq!(
        srv.post_json("/v1/sql", &json!({ "query": "SELECT 1 AS x" }))
            .status,
        200
    );
}

/// `history.state` is one array of 25 numbers per frame: a flat list is refused while parsed,
/// and a frame of the wrong width is refused with the frame it is.
#[test]
fn trajectory_history_is_one_array_per_frame() {
    let (dir, _) = store();
    let srv = TestServer::start(config(dir.path()));
    let body = |state: serde_json::Value| {
        json!({"model": "m", "history": {"state": state, "action": vec![vec![0.0; 2]; 4]},
               "future_action": [[0.1, 0.0]]})
    };
    let flat = srv.post_json("/v1/predict/trajectory", &body(json!(vec![0.0; 4 * 25])));
    assert_eq!(flat.error(422), "invalid_body");
    let mut frames = vec![vec![0.0; 25]; 4];
    frames[2] = vec![0.0; 24];
    let narrow = srv.post_json("/v1/predict/trajectory", &body(json!(frames)));
    assert_eq!(narrow.error(400), "bad_request");
    assert!(narrow.json()["error"]
        .as_str()
        .is_some_and(|e| e.contains("history.state[2] has 24 numbers; every frame has 25")));
    frames[2] = vec![0.0; 26];
    let wide = srv.post_json("/v1/predict/trajectory", &body(json!(frames)));
    assert_eq!(wide.error(400), "bad_request");
    assert!(wide.json()["error"]
        .as_str()
        .is_some_and(|e| e.contains("history.state[2] has 26 numbers")));
    // A well-formed body gets past the shape checks: to the model lookup (no such model) or,
    // in a build without libtorch, to the 501.
    frames[2] = vec![0.0; 25];
    let ok = srv.post_json("/v1/predict/trajectory", &body(json!(frames)));
    assert!(matches!(ok.status, 404 | 501), "{}", ok.text());
}
