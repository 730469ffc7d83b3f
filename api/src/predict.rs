//! Dynamics prediction over HTTP (SPEC §8): `POST /v1/predict/trajectory` answers the future
//! poses a named dynamics model (`mcrl dynamics train`) predicts, either for a history and
//! future actions given in the request or for a window of a stored log (`log_id` + `t_ns` of
//! the last history frame, with the true poses beside the prediction); `GET /v1/dynamics/models`
//! lists the models. Predictors are loaded on first use and reloaded when their `config.json`
//! changes. They need libtorch (the `torch` feature); without it both endpoints answer 501.

use axum::extract::State;
use axum::Json;
use mcrl_schemas::channels::{N_ACTION, N_STATE};

use crate::error::ApiError;
use crate::requests::{Frames, PredictRequest};
use crate::responses::{DynamicsModels, Prediction};
use crate::state::AppState;
use crate::util::{blocking, ApiJson};

/// The message of the 501 answered by builds without libtorch.
#[cfg(not(feature = "torch"))]
const NO_TORCH: &str = "dynamics prediction needs the trained predictors, and this server was \
     built without libtorch: rebuild with `cargo build --features torch` (`make build` does)";

/// Flattens frames of `C` numbers frame-major, checking each frame's width and that every
/// number is a finite f32; errors name the frame (`history.state[3]`).
fn flatten<const C: usize>(frames: Frames<C>, what: &str) -> Result<Vec<f32>, ApiError> {
    let rows = frames.0;
    if rows.is_empty() {
        return Err(ApiError::bad(format!("{what} has no frames")));
    }
    let mut flat = Vec::with_capacity(rows.len() * C);
    for (i, r) in rows.iter().enumerate() {
        if r.len() != C {
            return Err(ApiError::bad(format!(
                "{what}[{i}] has {} numbers; every frame has {C}",
                r.len()
            )));
        }
        for (j, x) in r.iter().enumerate() {
            let f = *x as f32;
            if !f.is_finite() {
                return Err(ApiError::bad(format!(
                    "{what}[{i}][{j}] = {x} is not a finite 32-bit number"
                )));
            }
            flat.push(f);
        }
    }
    Ok(flat)
}

/// The request's form, checked: a history and the future actions, or a stored window.
fn input(req: PredictRequest) -> Result<imp::Input, ApiError> {
    let by_window = req.history.is_some() || req.future_action.is_some();
    let by_log = req.log_id.is_some() || req.t_ns.is_some();
    if by_window == by_log {
        return Err(ApiError::bad(
            "give either `history` {state, action} + `future_action`, or `log_id` + `t_ns`",
        ));
    }
    if by_window {
        let (Some(h), Some(f)) = (req.history, req.future_action) else {
            return Err(ApiError::bad(
                "a window request needs both `history` {state, action} and `future_action`",
            ));
        };
        return Ok(imp::Input::Window {
            state: flatten::<N_STATE>(h.state, "history.state")?,
            action: flatten::<N_ACTION>(h.action, "history.action")?,
            future_action: flatten::<N_ACTION>(f, "future_action")?,
        });
    }
    let (Some(log_id), Some(t_ns)) = (req.log_id, req.t_ns) else {
        return Err(ApiError::bad(
            "a stored-window request needs both `log_id` and `t_ns`",
        ));
    };
    Ok(imp::Input::Stored { log_id, t_ns })
}

/// `POST /v1/predict/trajectory`.
#[utoipa::path(
    post,
    path = "/v1/predict/trajectory",
    summary = "Dynamics prediction (the paper's Task 2): future poses from a history and planned controls",
    description = "Predicts the next poses (x y z qx qy qz qw in the log's frame, one per 40 Hz frame) with a model trained by `mcrl dynamics train`. Either `history` (exactly the model's history length, one array per frame) and `future_action` (at most its horizon), or `log_id` + `t_ns` of a stored log's last history frame (the answer then has the true poses and the path so far). Lengths that do not fit the model are a 400 that names them.",
    request_body = PredictRequest,
    responses((status = 200, description = "The predicted poses", body = Prediction)),
)]
pub async fn predict_trajectory(
    State(st): State<AppState>,
    ApiJson(req): ApiJson<PredictRequest>,
) -> Result<Json<Prediction>, ApiError> {
    let model = req.model.clone();
    let input = input(req)?;
    let permit = st.limits.predict.enter()?;
    let store = st.cfg.store.clone();
    let prediction = blocking(move || {
        let _permit = permit;
        imp::predict(&store, &model, input)
    })
    .await?;
    Ok(Json(prediction))
}

/// `GET /v1/dynamics/models`.
#[utoipa::path(
    get,
    path = "/v1/dynamics/models",
    summary = "The store's dynamics models",
    description = "Each with its predictor, encoder, history and horizon, and test logs.",
    responses((status = 200, description = "The dynamics models", body = DynamicsModels)),
)]
pub async fn list_models(State(st): State<AppState>) -> Result<Json<DynamicsModels>, ApiError> {
    let store = st.cfg.store.clone();
    Ok(Json(blocking(move || imp::list(&store)).await?))
}

#[cfg(not(feature = "torch"))]
mod imp {
    use std::path::Path;

    use super::NO_TORCH;
    use crate::error::ApiError;
    use crate::responses::{DynamicsModels, Prediction};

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

    pub fn predict(_: &Path, _: &str, _: Input) -> Result<Prediction, ApiError> {
        Err(ApiError::NotImplemented(NO_TORCH.into()))
    }

    pub fn list(_: &Path) -> Result<DynamicsModels, ApiError> {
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
    use mcrl_dynamics::{stored_window, Pose, Predictor, SampleInput, Store};

    use crate::error::ApiError;
    use crate::responses::{self, DynamicsModel, DynamicsModels, Prediction};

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

    fn predictor(store: &Store, model: &str) -> Result<Arc<Mutex<Predictor>>, ApiError> {
        let models = store.dynamics_models()?;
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
        let dir = store.dynamics(model)?;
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

    fn poses(v: &[Pose]) -> Vec<responses::Pose> {
        v.iter().map(|p| p.map(|x| x as f32)).collect()
    }

    /// Seconds after the last history frame of `steps` predicted 40 Hz poses.
    fn times(steps: usize) -> Vec<f64> {
        (1..=steps).map(|k| k as f64 * 0.025).collect()
    }

    pub fn predict(root: &Path, model: &str, input: Input) -> Result<Prediction, ApiError> {
        let store = Store::open_existing(root)?;
        let p = predictor(&store, model)?;
        let p = p
            .lock()
            .map_err(|_| ApiError::Internal("predictor lock poisoned".into()))?;
        let w = p.window();
        let f = p.file();
        let mut out = Prediction {
            model: model.to_string(),
            predictor: f.predictor.name().to_string(),
            encoder: f.encoder.clone(),
            history_s: w.history_s(),
            horizon_s: w.horizon_s(),
            t_s: Vec::new(),
            poses: Vec::new(),
            log_id: None,
            t0_ns: None,
            t_ns: None,
            truth: None,
            history: None,
            pos_rmse_m: None,
            combined_rmse: None,
        };
        match input {
            Input::Window {
                state,
                action,
                future_action,
            } => {
                let s = SampleInput::from_parts(&state, &action, future_action)?;
                let pred = p.predict(std::slice::from_ref(&s))?;
                out.t_s = times(pred[0].len());
                out.poses = poses(&pred[0]);
            }
            Input::Stored { log_id, t_ns } => {
                if !store.frame_logs()?.contains(&log_id) {
                    return Err(ApiError::NotFound(format!(
                        "log '{log_id}' has no frames in the store"
                    )));
                }
                refuse_absent_channels(root, &log_id)?;
                let win = stored_window(&store, &log_id, t_ns, w)?;
                let pred = p.predict(std::slice::from_ref(&win.input))?;
                let pred = &pred[0];
                let (pos_rmse, combined_rmse) = errors(pred, &win.truth);
                out.t_s = times(pred.len());
                out.poses = poses(pred);
                out.log_id = Some(log_id);
                out.t0_ns = Some(win.t0_ns);
                out.t_ns = Some(win.t_ns.clone());
                out.truth = Some(poses(&win.truth));
                out.history = Some(poses(&win.history));
                out.pos_rmse_m = Some(pos_rmse);
                out.combined_rmse = Some(combined_rmse);
            }
        }
        Ok(out)
    }

    /// A stored log whose topic map left channels out (SPEC §11) has nulls where a dynamics
    /// model reads numbers: refuse it, naming the channels, rather than predict from zeros.
    fn refuse_absent_channels(root: &Path, log_id: &str) -> Result<(), ApiError> {
        let entry = mcrl_store::Store::at(root).catalog_entry(log_id)?;
        match entry {
            Some(e) if !e.absent_channels.is_empty() => Err(ApiError::BadRequest(format!(
                "log '{log_id}' lacks the channels {} (its topic map left them out), and a \
                 dynamics model reads all 27; send `history` and `future_action` instead",
                e.absent_channels.join(", ")
            ))),
            _ => Ok(()),
        }
    }

    /// Position RMSE (m) and the combined position + quaternion RMSE of a prediction.
    fn errors(pred: &[Pose], truth: &[Pose]) -> (f64, f64) {
        let n = pred.len() as f64;
        let pos2: f64 = pred
            .iter()
            .zip(truth)
            .map(|(a, b)| (0..3).map(|c| (a[c] - b[c]).powi(2)).sum::<f64>())
            .sum();
        let q2: f64 = pred
            .iter()
            .zip(truth)
            .map(|(a, b)| quat_err2(quat(a), quat(b)))
            .sum();
        ((pos2 / n).sqrt(), ((pos2 + q2) / (7.0 * n)).sqrt())
    }

    pub fn list(root: &Path) -> Result<DynamicsModels, ApiError> {
        let store = Store::open_existing(root)?;
        let mut models = Vec::new();
        for id in store.dynamics_models()? {
            let Ok(dir) = store.dynamics(&id) else {
                continue;
            };
            let Ok(text) = dir.read(mcrl_dynamics::DynamicsFile::Config) else {
                continue;
            };
            let Ok(f) = serde_json::from_str::<mcrl_dynamics::ModelFile>(&text) else {
                continue;
            };
            models.push(DynamicsModel {
                id,
                predictor: f.predictor.name().to_string(),
                encoder: f.encoder,
                history_s: f.window.history_s(),
                horizon_s: f.window.horizon_s(),
                test_logs: f.test_logs,
            });
        }
        Ok(DynamicsModels { models })
    }
}

/// What a dynamics error means for the client: bad input is a 400, the rest is the server's.
#[cfg(feature = "torch")]
impl From<mcrl_dynamics::DynError> for ApiError {
    fn from(e: mcrl_dynamics::DynError) -> Self {
        match e {
            mcrl_dynamics::DynError::Input(m) => ApiError::bad(m),
            other => ApiError::Internal(other.to_string()),
        }
    }
}
