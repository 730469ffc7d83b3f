//! Dynamics prediction over HTTP (SPEC §8): `POST /v1/predict/trajectory` answers the future
//! poses a named dynamics model (`mcrl dynamics train`) predicts, either for a history and
//! future actions given in the request or for a window of a stored log (`log_id` + `t_ns` of
//! the last history frame, with the true poses beside the prediction); `GET /v1/dynamics/models`
//! lists the models. Predictors are loaded on first use and reloaded when their `config.json`
//! changes. They need libtorch (the `torch` feature); without it both endpoints answer 501.

use axum::extract::State;
use axum::Json;
use serde::Deserialize;
use serde_json::Value;

use crate::error::ApiError;
use crate::handlers::Window;
use crate::state::AppState;
use crate::util::ApiJson;

/// The message of the 501 answered by builds without libtorch.
#[cfg(not(feature = "torch"))]
const NO_TORCH: &str = "dynamics prediction needs the trained predictors, and this server was \
     built without libtorch: rebuild with `cargo build --features torch` (`make build` does)";

/// A history of frames: `state` frames × 25 and `action` frames × 2 (nested or flat).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct History {
    state: Window,
    action: Window,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PredictRequest {
    /// The dynamics model id (`dynamics/model=<id>/`).
    model: String,
    /// Form 1: a history and the future actions.
    history: Option<History>,
    future_action: Option<Window>,
    /// Form 2: a stored log and the `t_ns` of the last history frame.
    log_id: Option<String>,
    t_ns: Option<i64>,
}

/// Flattens a window of `channels` numbers per frame, checking shape and finiteness.
fn frames(w: Window, channels: usize, what: &str) -> Result<Vec<f32>, ApiError> {
    let flat: Vec<f64> = match w {
        Window::Flat(v) => v,
        Window::Nested(rows) => {
            if let Some((i, r)) = rows.iter().enumerate().find(|(_, r)| r.len() != channels) {
                return Err(ApiError::bad(format!(
                    "{what}[{i}] has {} numbers; every frame has {channels}",
                    r.len()
                )));
            }
            rows.into_iter().flatten().collect()
        }
    };
    if flat.is_empty() || !flat.len().is_multiple_of(channels) {
        return Err(ApiError::bad(format!(
            "{what} must be frames × {channels} numbers, got {}",
            flat.len()
        )));
    }
    flat.iter()
        .enumerate()
        .map(|(i, x)| {
            let f = *x as f32;
            if f.is_finite() {
                Ok(f)
            } else {
                Err(ApiError::bad(format!(
                    "{what}[{}][{}] = {x} is not a finite 32-bit number",
                    i / channels,
                    i % channels
                )))
            }
        })
        .collect()
}

/// `POST /v1/predict/trajectory`.
pub async fn predict_trajectory(
    State(st): State<AppState>,
    ApiJson(req): ApiJson<PredictRequest>,
) -> Result<Json<Value>, ApiError> {
    let by_window = req.history.is_some() || req.future_action.is_some();
    let by_log = req.log_id.is_some() || req.t_ns.is_some();
    if by_window == by_log {
        return Err(ApiError::bad(
            "give either `history` {state, action} + `future_action`, or `log_id` + `t_ns`",
        ));
    }
    let input = if by_window {
        let (Some(h), Some(f)) = (req.history, req.future_action) else {
            return Err(ApiError::bad(
                "a window request needs both `history` {state, action} and `future_action`",
            ));
        };
        use mcrl_schemas::channels::{N_ACTION, N_STATE};
        let state = frames(h.state, N_STATE, "history.state")?;
        let action = frames(h.action, N_ACTION, "history.action")?;
        let fut = frames(f, N_ACTION, "future_action")?;
        imp::Input::Window {
            state,
            action,
            future_action: fut,
        }
    } else {
        let (Some(log_id), Some(t_ns)) = (req.log_id, req.t_ns) else {
            return Err(ApiError::bad(
                "a stored-window request needs both `log_id` and `t_ns`",
            ));
        };
        imp::Input::Stored { log_id, t_ns }
    };
    let permit = st.limits.predict.enter()?;
    let store = st.cfg.store.clone();
    let model = req.model;
    tokio::task::spawn_blocking(move || {
        let _permit = permit;
        imp::predict(&store, &model, input)
    })
    .await
    .map_err(|e| ApiError::Internal(format!("prediction task: {e}")))?
    .map(Json)
}

/// `GET /v1/dynamics/models`.
pub async fn list_models(State(st): State<AppState>) -> Result<Json<Value>, ApiError> {
    let store = st.cfg.store.clone();
    tokio::task::spawn_blocking(move || imp::list(&store))
        .await
        .map_err(|e| ApiError::Internal(format!("listing task: {e}")))?
        .map(Json)
}

#[cfg(not(feature = "torch"))]
mod imp {
    use std::path::Path;

    use serde_json::Value;

    use super::NO_TORCH;
    use crate::error::ApiError;

    // Built from the request (so bad input is still a 4xx) but never read without libtorch.
    #[allow(dead_code)]
    pub enum Input {
        Window {
            state: Vec<f32>,
            action: Vec<f32>,
            future_action: Vec<f32>,
        },
        Stored {
            log_id: String,
            t_ns: i64,
        },
    }

    pub fn predict(_: &Path, _: &str, _: Input) -> Result<Value, ApiError> {
        Err(ApiError::NotImplemented(NO_TORCH.into()))
    }

    pub fn list(_: &Path) -> Result<Value, ApiError> {
        Err(ApiError::NotImplemented(NO_TORCH.into()))
    }
}

#[cfg(feature = "torch")]
mod imp {
    //! The only code here that touches `mcrl_dynamics` (and so libtorch).
    use std::collections::HashMap;
    use std::path::{Path, PathBuf};
    use std::sync::{Arc, Mutex, OnceLock};
    use std::time::SystemTime;

    use mcrl_dynamics::{quat, quat_err2};
    use mcrl_dynamics::{stored_window, DynError, Pose, Predictor, SampleInput, Store};
    use serde_json::{json, Value};

    use crate::error::ApiError;

    pub enum Input {
        Window {
            state: Vec<f32>,
            action: Vec<f32>,
            future_action: Vec<f32>,
        },
        Stored {
            log_id: String,
            t_ns: i64,
        },
    }

    type Cached = (Option<SystemTime>, Arc<Mutex<Predictor>>);

    /// Loaded predictors by (store, model), with the config's modification time they were
    /// loaded at (a retrained model is reloaded).
    fn cache() -> &'static Mutex<HashMap<(PathBuf, String), Cached>> {
        static CACHE: OnceLock<Mutex<HashMap<(PathBuf, String), Cached>>> = OnceLock::new();
        CACHE.get_or_init(Default::default)
    }

    fn open(root: &Path) -> Result<Store, ApiError> {
        Store::open_existing(root).map_err(|e| ApiError::Store(e.to_string()))
    }

    fn known(store: &Store) -> Result<Vec<String>, ApiError> {
        store
            .dynamics_models()
            .map_err(|e| ApiError::Store(e.to_string()))
    }

    fn predictor(store: &Store, model: &str) -> Result<Arc<Mutex<Predictor>>, ApiError> {
        let models = known(store)?;
        if !models.iter().any(|m| m == model) {
            return Err(ApiError::NotFound(format!(
                "unknown dynamics model '{model}' (known: {}); train one with `mcrl dynamics train`",
                if models.is_empty() {
                    "none".to_string()
                } else {
                    models.join(", ")
                }
            )));
        }
        let dir = store
            .dynamics(model)
            .map_err(|e| ApiError::bad(e.to_string()))?;
        let stamp = std::fs::metadata(dir.file(mcrl_dynamics::DynamicsFile::Config))
            .and_then(|m| m.modified())
            .ok();
        let key = (store.root().to_path_buf(), model.to_string());
        let mut c = cache()
            .lock()
            .map_err(|_| ApiError::Internal("predictor cache lock poisoned".into()))?;
        if let Some((s, p)) = c.get(&key) {
            if *s == stamp {
                return Ok(p.clone());
            }
        }
        let p = Predictor::load(store, model, "cpu").map_err(|e| {
            ApiError::Unavailable(format!("cannot load dynamics model '{model}': {e}"))
        })?;
        let p = Arc::new(Mutex::new(p));
        c.insert(key, (stamp, p.clone()));
        Ok(p)
    }

    fn client(e: DynError) -> ApiError {
        match e {
            DynError::Input(m) => ApiError::bad(m),
            other => ApiError::Internal(other.to_string()),
        }
    }

    fn poses(v: &[Pose]) -> Value {
        json!(v.iter().map(|p| p.map(|x| x as f32)).collect::<Vec<_>>())
    }

    pub fn predict(root: &Path, model: &str, input: Input) -> Result<Value, ApiError> {
        let store = open(root)?;
        let p = predictor(&store, model)?;
        let p = p
            .lock()
            .map_err(|_| ApiError::Internal("predictor lock poisoned".into()))?;
        let w = p.window();
        let f = p.file();
        let mut out = json!({
            "model": model,
            "predictor": f.predictor.name(),
            "encoder": f.encoder,
            "history_s": w.history_s(),
            "horizon_s": w.horizon_s(),
        });
        match input {
            Input::Window {
                state,
                action,
                future_action,
            } => {
                let s = SampleInput::from_parts(&state, &action, future_action).map_err(client)?;
                let pred = p.predict(std::slice::from_ref(&s)).map_err(client)?;
                let steps = pred[0].len();
                out["t_s"] = json!((1..=steps).map(|k| k as f64 * 0.025).collect::<Vec<_>>());
                out["poses"] = poses(&pred[0]);
            }
            Input::Stored { log_id, t_ns } => {
                let logs = store
                    .frame_logs()
                    .map_err(|e| ApiError::Store(e.to_string()))?;
                if !logs.contains(&log_id) {
                    return Err(ApiError::NotFound(format!(
                        "log '{log_id}' has no frames in the store"
                    )));
                }
                let win = stored_window(&store, &log_id, t_ns, w).map_err(client)?;
                let pred = p
                    .predict(std::slice::from_ref(&win.input))
                    .map_err(client)?;
                let pred = &pred[0];
                let n = pred.len() as f64;
                let pos2: f64 = pred
                    .iter()
                    .zip(&win.truth)
                    .map(|(a, b)| (0..3).map(|c| (a[c] - b[c]).powi(2)).sum::<f64>())
                    .sum();
                let q2: f64 = pred
                    .iter()
                    .zip(&win.truth)
                    .map(|(a, b)| quat_err2(quat(a), quat(b)))
                    .sum();
                out["log_id"] = json!(log_id);
                out["t0_ns"] = json!(win.t0_ns);
                out["t_ns"] = json!(win.t_ns);
                out["t_s"] = json!((1..=pred.len())
                    .map(|k| k as f64 * 0.025)
                    .collect::<Vec<_>>());
                out["poses"] = poses(pred);
                out["truth"] = poses(&win.truth);
                out["history"] = poses(&win.history);
                out["pos_rmse_m"] = json!((pos2 / n).sqrt());
                out["combined_rmse"] = json!(((pos2 + q2) / (7.0 * n)).sqrt());
            }
        }
        Ok(out)
    }

    pub fn list(root: &Path) -> Result<Value, ApiError> {
        let store = open(root)?;
        let mut models = Vec::new();
        for id in known(&store)? {
            let Ok(dir) = store.dynamics(&id) else {
                continue;
            };
            let Ok(text) = dir.read(mcrl_dynamics::DynamicsFile::Config) else {
                continue;
            };
            let Ok(f) = serde_json::from_str::<mcrl_dynamics::ModelFile>(&text) else {
                continue;
            };
            models.push(json!({
                "id": id,
                "predictor": f.predictor.name(),
                "encoder": f.encoder,
                "history_s": f.window.history_s(),
                "horizon_s": f.window.horizon_s(),
                "test_logs": f.test_logs,
            }));
        }
        Ok(json!({ "models": models }))
    }
}
