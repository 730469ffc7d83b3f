//! The frozen locomotion (state) encoder of a trained MCRL4OR model, for downstream tasks
//! such as dynamics prediction (paper §4.2 Task 2 and its appendix): load model `M` from the
//! store, keep every weight frozen and the model in eval mode (BatchNorm uses its running
//! statistics, nothing is updated), and encode state windows (B, T, 25) of any length up to
//! 240 frames into the model's 128-d locomotion space. Shorter windows are left-padded to the
//! encoder's 240 frames by replicating their first frame, as the paper's appendix describes.
//!
//! A model pretrained with `--objective simclr` loads the same way (its state encoder and
//! projector are the trained parts); [`StateEncoder::objective`] tells the two apart.
//!
//! This is the stable entry point for downstream crates: it depends only on
//! [`crate::checkpoint::load_model`] and [`crate::model::Mcrl::encode_state`], whatever
//! architecture the model has inside.

use std::path::Path;

use tch::{Device, Kind, Tensor};

use mcrl_schemas::channels::{N_STATE, WINDOW_FRAMES};

use crate::checkpoint::{load_model, named_cpu, LoadedModel};
use crate::error::TrainError;

/// Name prefixes of the variables that the locomotion embedding depends on.
const STATE_PREFIXES: [&str; 2] = ["state_encoder.", "state_projector."];

pub struct StateEncoder {
    model: LoadedModel,
    device: Device,
    model_id: String,
}

impl std::fmt::Debug for StateEncoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StateEncoder")
            .field("model_id", &self.model_id)
            .field("device", &self.device)
            .finish()
    }
}

impl StateEncoder {
    /// Loads `<store>/models/<model_id>/` (its last checkpoint) onto `device`, frozen.
    pub fn load(store: &Path, model_id: &str, device: Device) -> Result<Self, TrainError> {
        let mut model = load_model(store, model_id, device)?;
        model.vs.freeze();
        Ok(Self {
            model,
            device,
            model_id: model_id.to_string(),
        })
    }

    pub fn model_id(&self) -> &str {
        &self.model_id
    }

    pub fn device(&self) -> Device {
        self.device
    }

    /// What the model was pretrained for (MCRL4OR, or the single-modal SimCLR baseline).
    pub fn objective(&self) -> crate::model::Objective {
        self.model.config.objective
    }

    /// Width of the embedding (128).
    pub fn dim(&self) -> i64 {
        self.model.config.embed_dim
    }

    /// The number of frames the encoder sees (240); shorter inputs are padded to it.
    pub fn window_frames(&self) -> usize {
        WINDOW_FRAMES
    }

    /// Left-pads (B, T, C) to 240 frames by repeating frame 0.
    pub fn pad(state: &Tensor) -> Tensor {
        let t = state.size()[1];
        let want = WINDOW_FRAMES as i64;
        if t >= want {
            return state.shallow_clone();
        }
        let first = state.narrow(1, 0, 1).expand([-1, want - t, -1], false);
        Tensor::cat(&[first, state.shallow_clone()], 1)
    }

    /// Encodes states (B, T, 25), 1 ≤ T ≤ 240, into L2-normalised (B, 128) embeddings on the
    /// encoder's device, without gradients.
    pub fn encode(&self, state: &Tensor) -> Result<Tensor, TrainError> {
        let size = state.size();
        let ok = size.len() == 3
            && size[2] == N_STATE as i64
            && size[1] >= 1
            && size[1] <= WINDOW_FRAMES as i64
            && size[0] >= 1;
        if !ok {
            return Err(TrainError::Input(format!(
                "the state encoder takes (batch, frames ≤ {WINDOW_FRAMES}, {N_STATE}) windows, not {size:?}"
            )));
        }
        let _g = tch::no_grad_guard();
        let x = Self::pad(&state.to_device(self.device).to_kind(Kind::Float));
        Ok(self.model.model.encode_state(&x, false))
    }

    /// CPU copies of the variables the locomotion embedding depends on (`state_encoder.*`,
    /// `state_projector.*`, BatchNorm statistics included), sorted by name.
    pub fn parameters(&self) -> Vec<(String, Tensor)> {
        named_cpu(&self.model.vs)
            .into_iter()
            .filter(|(n, _)| STATE_PREFIXES.iter().any(|p| n.starts_with(p)))
            .collect()
    }

    /// Whether any variable of the loaded model would receive a gradient (false once frozen).
    pub fn any_trainable(&self) -> bool {
        self.model
            .vs
            .variables()
            .values()
            .any(|t| t.requires_grad())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn padding_replicates_the_first_frame() {
        let x = Tensor::arange(2 * 3 * 25, (Kind::Float, Device::Cpu)).view([2, 3, 25]);
        let p = StateEncoder::pad(&x);
        assert_eq!(p.size(), vec![2, 240, 25]);
        let first = x.narrow(1, 0, 1);
        let diff = (p.narrow(1, 0, 237) - first).abs().max().double_value(&[]);
        assert_eq!(diff, 0.0);
        let tail = (p.narrow(1, 237, 3) - &x).abs().max().double_value(&[]);
        assert_eq!(tail, 0.0);
    }
}
