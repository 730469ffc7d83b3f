//! What a dynamics model is: its kind, window, fitted or learned parameters, and the
//! `config.json` that describes it in the store (written before training starts, completed
//! when it ends), plus the per-epoch training state of `ckpt/state.json`.

use serde::{Deserialize, Serialize};

use mcrl_trainer::Objective;

use crate::features::Normaliser;
use crate::kbm::KbmFit;
use crate::nets::NetConfig;
use crate::sample::Window;

/// Which predictor (`--predictor`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PredictorKind {
    Kbm,
    Gru,
    Informer,
}

impl PredictorKind {
    pub fn name(self) -> &'static str {
        match self {
            Self::Kbm => "kbm",
            Self::Gru => "gru",
            Self::Informer => "informer",
        }
    }
}

impl std::str::FromStr for PredictorKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "kbm" => Ok(Self::Kbm),
            "gru" => Ok(Self::Gru),
            "informer" => Ok(Self::Informer),
            o => Err(format!(
                "unknown predictor `{o}` (expected kbm, gru or informer)"
            )),
        }
    }
}

impl ModelFile {
    /// The encoder's pretraining objective, MCRL4OR when not recorded.
    pub fn encoder_objective(&self) -> Option<Objective> {
        self.encoder
            .as_ref()
            .map(|_| self.encoder_objective.unwrap_or_default())
    }
}

/// `dynamics/model=<id>/config.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelFile {
    pub model_id: String,
    pub predictor: PredictorKind,
    /// The MCRL4OR model whose frozen locomotion encoder feeds the network.
    pub encoder: Option<String>,
    /// What that encoder was pretrained with (MCRL4OR, or the appendix's single-modal SimCLR
    /// baseline); None without an encoder, and in configs written before it was recorded
    /// (which were all MCRL4OR).
    #[serde(default)]
    pub encoder_objective: Option<Objective>,
    pub window: Window,
    /// KBM integration step (s).
    pub dt: f64,
    pub kbm: Option<KbmFit>,
    pub net: Option<NetConfig>,
    pub normaliser: Option<Normaliser>,
    pub train_splits: Vec<String>,
    pub test_splits: Vec<String>,
    pub train_logs: Vec<String>,
    pub test_logs: Vec<String>,
    pub train_samples: usize,
    pub test_samples: usize,
    /// Epochs asked for (the checkpoint says how many are done).
    pub epochs: usize,
    pub batch_size: usize,
    pub lr: f64,
    pub seed: u64,
    /// Learnable parameters (0 for the KBM's six fitted numbers are not counted).
    pub parameters: i64,
}

/// One finished epoch.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochMetrics {
    pub epoch: usize,
    pub steps: u64,
    pub samples: u64,
    pub loss_mean: f64,
    pub lr: f64,
    pub seconds: f64,
    pub samples_per_s: f64,
}

/// `ckpt/state.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    pub epochs_done: usize,
    pub global_step: u64,
    pub adam_step: i64,
    pub metrics: Vec<EpochMetrics>,
}
