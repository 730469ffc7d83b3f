//! A dynamics model loaded for prediction: from `config.json` and its checkpoint (plus, for a
//! model with `--encoder M`, MCRL4OR model M's frozen locomotion encoder), it turns
//! [`SampleInput`]s into future poses. Training, evaluation of the test split and the API's
//! `/v1/predict/trajectory` all go through [`Predictor::predict`].

use mcrl_schemas::channels::{N_ACTION, N_STATE};
use mcrl_store::{DynamicsFile, Store};
use mcrl_trainer::StateEncoder;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::baselines;
use crate::error::DynError;
use crate::features::{history_features, N_FEAT};
use crate::geometry::{Pose, POSE_LEN};
use crate::kbm::KbmParams;
use crate::model::{ModelFile, PredictorKind};
use crate::nets::{DynamicsNet, NetInput};
use crate::sample::{contiguous, Dataset, SampleInput, Window};

/// Samples per forward pass at prediction time.
const CHUNK: usize = 256;

pub(crate) struct NetParts {
    /// Owns the network's variables (the layers hold views of them).
    pub _vs: VarStore,
    pub net: DynamicsNet,
    pub encoder: Option<StateEncoder>,
}

pub(crate) enum Inner {
    Kbm(KbmParams),
    Net(Box<NetParts>),
}

pub struct Predictor {
    file: ModelFile,
    inner: Inner,
    device: Device,
}

impl std::fmt::Debug for Predictor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Predictor")
            .field("model_id", &self.file.model_id)
            .field("predictor", &self.file.predictor)
            .field("encoder", &self.file.encoder)
            .finish()
    }
}

pub(crate) fn read_model_file(store: &Store, model_id: &str) -> Result<ModelFile, DynError> {
    let dir = store.dynamics(model_id)?;
    let text = dir.read(DynamicsFile::Config)?;
    serde_json::from_str(&text).map_err(DynError::json(format!(
        "{}",
        dir.file(DynamicsFile::Config).display()
    )))
}

/// Stacks inputs into network tensors on `device` (embeddings from `encoder` when given).
pub(crate) fn net_input(
    inputs: &[SampleInput],
    encoder: Option<&StateEncoder>,
    device: Device,
) -> Result<NetInput, DynError> {
    let b = inputs.len() as i64;
    let h = inputs[0].history_frames() as i64;
    let f = inputs[0].horizon() as i64;
    let mut hist = Vec::with_capacity((b * h) as usize * N_FEAT);
    let mut fut = Vec::with_capacity((b * f) as usize * N_ACTION);
    for s in inputs {
        hist.extend(history_features(s));
        fut.extend_from_slice(&s.future_action);
    }
    let emb = match encoder {
        Some(enc) => {
            let state: Vec<f32> = inputs.iter().flat_map(|s| s.history_state()).collect();
            let st = Tensor::from_slice(&state).view([b, h, N_STATE as i64]);
            Some(enc.encode(&st)?.to_device(device))
        }
        None => None,
    };
    Ok(NetInput {
        hist: Tensor::from_slice(&hist)
            .view([b, h, N_FEAT as i64])
            .to_device(device),
        fut: Tensor::from_slice(&fut)
            .view([b, f, N_ACTION as i64])
            .to_device(device),
        emb,
    })
}

/// (B, f, 7) relative poses → rows of poses.
pub(crate) fn tensor_poses(t: &Tensor) -> Result<Vec<Vec<Pose>>, DynError> {
    let size = t.size();
    let (b, f) = (size[0] as usize, size[1] as usize);
    let flat: Vec<f32> = Vec::<f32>::try_from(
        t.to_device(Device::Cpu)
            .to_kind(Kind::Float)
            .contiguous()
            .view([-1]),
    )
    .map_err(DynError::torch("copying predictions to the host"))?;
    Ok((0..b)
        .map(|i| {
            (0..f)
                .map(|k| {
                    let o = (i * f + k) * POSE_LEN;
                    let mut p = [0f64; POSE_LEN];
                    for c in 0..POSE_LEN {
                        p[c] = flat[o + c] as f64;
                    }
                    p
                })
                .collect()
        })
        .collect())
}

impl Predictor {
    pub(crate) fn from_parts(file: ModelFile, inner: Inner, device: Device) -> Self {
        Self {
            file,
            inner,
            device,
        }
    }

    /// Loads `dynamics/model=<id>/` onto `device` (`cpu`, `cuda`, `auto`, …).
    pub fn load(store: &Store, model_id: &str, device: &str) -> Result<Self, DynError> {
        let file = read_model_file(store, model_id)?;
        let device = mcrl_trainer::parse_device(device)?;
        let bad = |reason: String| DynError::BadModel {
            model_id: model_id.to_string(),
            reason,
        };
        let inner = match file.predictor {
            PredictorKind::Kbm => Inner::Kbm(
                file.kbm
                    .as_ref()
                    .ok_or_else(|| bad("its config.json has no fitted KBM parameters".into()))?
                    .params,
            ),
            PredictorKind::Gru | PredictorKind::Informer => {
                let ckpt = store
                    .dynamics(model_id)?
                    .folder()
                    .checkpoint()
                    .ok_or_else(|| {
                        bad(
                            "it has no checkpoint yet (its training has not finished an epoch)"
                                .into(),
                        )
                    })?;
                let (net_cfg, norm) = match (&file.net, &file.normaliser) {
                    (Some(n), Some(m)) => (n, m),
                    _ => return Err(bad("its config.json lacks the network or normaliser".into())),
                };
                let encoder = match &file.encoder {
                    Some(m) => Some(StateEncoder::load(store.root(), m, device)?),
                    None => None,
                };
                let mut vs = VarStore::new(device);
                let net =
                    DynamicsNet::new(&vs.root(), net_cfg, norm, encoder.as_ref().map(|e| e.dim()))?;
                let weights = ckpt.weights;
                vs.load(&weights)
                    .map_err(|e| bad(format!("{} does not fit: {e}", weights.display())))?;
                vs.freeze();
                Inner::Net(Box::new(NetParts {
                    _vs: vs,
                    net,
                    encoder,
                }))
            }
        };
        Ok(Self {
            file,
            inner,
            device,
        })
    }

    pub fn file(&self) -> &ModelFile {
        &self.file
    }

    pub fn model_id(&self) -> &str {
        &self.file.model_id
    }

    pub fn window(&self) -> Window {
        self.file.window
    }

    fn check(&self, inputs: &[SampleInput]) -> Result<(), DynError> {
        let w = self.window();
        for (i, s) in inputs.iter().enumerate() {
            s.check()?;
            if s.history_frames() != w.history {
                return Err(DynError::Input(format!(
                    "sample {i} has {} history frames; model {} was trained on {} ({} s at 40 Hz)",
                    s.history_frames(),
                    self.model_id(),
                    w.history,
                    w.history_s()
                )));
            }
            if s.horizon() > w.horizon {
                return Err(DynError::Input(format!(
                    "sample {i} asks for {} future steps; model {} predicts at most {} ({} s)",
                    s.horizon(),
                    self.model_id(),
                    w.horizon,
                    w.horizon_s()
                )));
            }
        }
        Ok(())
    }

    /// Predicted poses relative to each sample's anchor.
    pub fn predict_rel(&self, inputs: &[SampleInput]) -> Result<Vec<Vec<Pose>>, DynError> {
        self.check(inputs)?;
        match &self.inner {
            Inner::Kbm(p) => inputs.iter().map(|s| p.rollout(s, self.file.dt)).collect(),
            Inner::Net(parts) => {
                let _g = tch::no_grad_guard();
                parts.net.reseed(0);
                let mut out = Vec::with_capacity(inputs.len());
                // Samples of one forward pass must share a horizon.
                let mut i = 0;
                while i < inputs.len() {
                    let f = inputs[i].horizon();
                    let mut j = i;
                    while j < inputs.len() && j - i < CHUNK && inputs[j].horizon() == f {
                        j += 1;
                    }
                    let x = net_input(&inputs[i..j], parts.encoder.as_ref(), self.device)?;
                    out.extend(tensor_poses(&parts.net.forward_t(&x, false)?)?);
                    i = j;
                }
                Ok(out)
            }
        }
    }

    /// Predicted poses in the log's frame (quaternions normalised).
    pub fn predict(&self, inputs: &[SampleInput]) -> Result<Vec<Vec<Pose>>, DynError> {
        let rel = self.predict_rel(inputs)?;
        Ok(inputs
            .iter()
            .zip(rel)
            .map(|(s, r)| {
                let a = s.anchor();
                r.iter().map(|p| a.to_log(p)).collect()
            })
            .collect())
    }
}

/// A window of a stored log around a chosen time, for predictions against the truth.
#[derive(Clone, Debug)]
pub struct StoredWindow {
    pub log_id: String,
    /// `t_ns` of the last history frame.
    pub t0_ns: i64,
    pub input: SampleInput,
    /// The frames' `t_ns` of the horizon steps and the true poses there.
    pub t_ns: Vec<i64>,
    pub truth: Vec<Pose>,
    /// The history poses (for plotting the path so far).
    pub history: Vec<Pose>,
}

/// Cuts the window whose last history frame is the frame nearest `t_ns` (within half a frame)
/// from `log_id`'s frames.
pub fn stored_window(
    store: &Store,
    log_id: &str,
    t_ns: i64,
    window: Window,
) -> Result<StoredWindow, DynError> {
    let frames = store.read_frames(log_id)?;
    let e = match frames.t_ns.binary_search(&t_ns) {
        Ok(i) => i,
        Err(i) => {
            let cands = [i.checked_sub(1), (i < frames.len()).then_some(i)];
            cands
                .into_iter()
                .flatten()
                .min_by_key(|&j| (frames.t_ns[j] - t_ns).abs())
                .filter(|&j| {
                    (frames.t_ns[j] - t_ns).abs()
                        <= mcrl_schemas::channels::FRAME_STEP_NS / 2
                })
                .ok_or_else(|| {
                    DynError::Input(format!(
                        "t_ns {t_ns} is not within half a frame of any frame of log {log_id} ({} … {})",
                        frames.t_ns.first().copied().unwrap_or(0),
                        frames.t_ns.last().copied().unwrap_or(0)
                    ))
                })?
        }
    };
    let (h, f) = (window.history, window.horizon);
    if e + 1 < h || e + f >= frames.len() || !contiguous(&frames, e + 1 - h, e + 1 + f) {
        return Err(DynError::Input(format!(
            "log {log_id} has no window of {} s history and {} s horizon of valid frames ending the history at t_ns {}",
            window.history_s(),
            window.horizon_s(),
            frames.t_ns[e]
        )));
    }
    let start = e + 1 - h;
    let logs = vec![frames];
    let d = Dataset {
        logs,
        samples: vec![crate::sample::SampleRef { log: 0, start }],
        window,
    };
    let input = d.input(0);
    let history = (start..=e)
        .map(|j| crate::geometry::frame_pose(d.logs[0].frame(j)))
        .collect();
    Ok(StoredWindow {
        log_id: log_id.to_string(),
        t0_ns: d.t0_ns(0),
        t_ns: (1..=f).map(|k| d.t_ns(0, k)).collect(),
        truth: d.truth(0),
        input,
        history,
    })
}

/// Poses of the reference baselines in the log's frame.
pub fn baseline_poses(input: &SampleInput, constant_velocity: bool) -> Vec<Pose> {
    let a = input.anchor();
    let rel = if constant_velocity {
        baselines::constant_velocity(input)
    } else {
        baselines::hold_still(input)
    };
    rel.iter().map(|p| a.to_log(p)).collect()
}
