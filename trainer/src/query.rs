//! Query-time encoders for the API: a trained model loaded once, encoding one locomotion
//! window or one (image, action) scene into the same 128-d L2-normalised spaces as the stored
//! embeddings. Thread-safe (the model sits behind a mutex; libtorch parallelises inside a call).

use std::path::Path;
use std::sync::Mutex;

use tch::{Device, Tensor};

use mcrl_schemas::channels::{N_ACTION, N_STATE, WINDOW_FRAMES};

use crate::checkpoint::{load_model, LoadedModel};
use crate::data::decode_image;
use crate::error::TrainError;
use crate::model::ModelConfig;
use crate::train::parse_device;

pub struct QueryEncoder {
    inner: Mutex<LoadedModel>,
    device: Device,
    config: ModelConfig,
    model_id: String,
}

impl std::fmt::Debug for QueryEncoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("QueryEncoder")
            .field("model_id", &self.model_id)
            .field("device", &self.device)
            .finish()
    }
}

impl QueryEncoder {
    /// Loads `<store_root>/models/<model_id>/` (last checkpoint) onto `device`.
    pub fn load(store_root: &Path, model_id: &str, device: &str) -> Result<Self, TrainError> {
        let device = parse_device(device)?;
        let loaded = load_model(store_root, model_id, device)?;
        Ok(Self {
            config: loaded.config.clone(),
            inner: Mutex::new(loaded),
            device,
            model_id: model_id.to_string(),
        })
    }

    pub fn config(&self) -> &ModelConfig {
        &self.config
    }

    pub fn model_id(&self) -> &str {
        &self.model_id
    }

    fn with_model<T>(&self, f: impl FnOnce(&LoadedModel) -> T) -> T {
        let guard = match self.inner.lock() {
            Ok(g) => g,
            Err(p) => p.into_inner(),
        };
        let _ng = tch::no_grad_guard();
        f(&guard)
    }

    fn window(&self, values: &[f32], channels: usize, what: &str) -> Result<Tensor, TrainError> {
        let want = WINDOW_FRAMES * channels;
        if values.len() != want {
            return Err(TrainError::Input(format!(
                "a {what} window has {want} values ({WINDOW_FRAMES} frames × {channels} channels, frame-major), not {}",
                values.len()
            )));
        }
        if values.iter().any(|v| !v.is_finite()) {
            return Err(TrainError::Input(format!(
                "the {what} window holds a NaN or infinite value"
            )));
        }
        Ok(Tensor::from_slice(values)
            .view([1, WINDOW_FRAMES as i64, channels as i64])
            .to_device(self.device))
    }

    fn to_vec(t: &Tensor) -> Result<Vec<f32>, TrainError> {
        let t = t.to_device(Device::Cpu).contiguous().view([-1]);
        Vec::<f32>::try_from(&t).map_err(TrainError::torch("copying an embedding to the host"))
    }

    /// Locomotion embedding of a state window: 240 × 25 values, frame-major.
    pub fn encode_state(&self, state: &[f32]) -> Result<Vec<f32>, TrainError> {
        let x = self.window(state, N_STATE, "state")?;
        let e = self.with_model(|m| m.model.encode_state(&x, false));
        Self::to_vec(&e)
    }

    /// Scene embedding of a JPEG observation and an action window (240 × 2, frame-major;
    /// ignored by a mask-action model).
    pub fn encode_scene(&self, jpeg: &[u8], action: &[f32]) -> Result<Vec<f32>, TrainError> {
        let a = self.window(action, N_ACTION, "action")?;
        let (h, w) = (
            self.config.vision.image_height,
            self.config.vision.image_width,
        );
        let pixels = decode_image(jpeg, h as u32, w as u32).map_err(TrainError::Input)?;
        let img = Tensor::from_slice(&pixels)
            .view([1, h, w, 3])
            .to_device(self.device);
        let (scene, _) = self.with_model(|m| m.model.encode_scene(&img, &a, false));
        Self::to_vec(&scene)
    }
}

#[cfg(test)]
mod tests {
    fn send_sync<T: Send + Sync>() {}

    #[test]
    fn query_encoder_can_be_shared_across_threads() {
        send_sync::<super::QueryEncoder>();
    }
}
