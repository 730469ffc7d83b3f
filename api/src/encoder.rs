//! Query-time encoders for searches by raw windows (`state`, or `image` + `action`). With the
//! `torch` feature they call `mcrl_trainer::QueryEncoder` (loaded once per model, on the CPU);
//! without it every such query answers 501 with how to enable it. All libtorch-dependent code
//! is in the `torch` submodule.

use std::path::PathBuf;

use crate::error::ApiError;

/// The message of the 501 answered by builds without libtorch.
#[cfg(not(feature = "torch"))]
pub const NO_TORCH: &str = "querying by a raw state window or image+action needs the trained \
     encoders, and this server was built without libtorch: rebuild with `cargo build --features \
     torch` (`make build` does), or query by `triplet_id` or `embedding`";

/// Encoders, per model, loaded lazily from `<store>/models/<id>/`.
pub struct Encoders {
    #[cfg_attr(not(feature = "torch"), allow(dead_code))]
    store: PathBuf,
    #[cfg(feature = "torch")]
    cache: std::sync::Mutex<
        std::collections::HashMap<String, std::sync::Arc<std::sync::Mutex<torch::Encoder>>>,
    >,
}

impl Encoders {
    pub fn new(store: PathBuf) -> Self {
        Self {
            store,
            #[cfg(feature = "torch")]
            cache: Default::default(),
        }
    }

    /// Whether this build can encode raw windows.
    pub fn available() -> bool {
        cfg!(feature = "torch")
    }

    /// Whether raw windows can be encoded for `model`: a build with libtorch and a trained
    /// checkpoint of the model in the store.
    #[cfg_attr(not(feature = "torch"), allow(unused_variables))]
    pub fn can_encode(&self, model: &str) -> bool {
        #[cfg(feature = "torch")]
        {
            mcrl_trainer::find_checkpoint(&mcrl_trainer::model_dir(&self.store, model)).is_some()
        }
        #[cfg(not(feature = "torch"))]
        false
    }

    /// Encodes a 240·25 frame-major locomotion window to the model's locomotion space.
    #[cfg_attr(not(feature = "torch"), allow(unused_variables))]
    // The `return` ends the torch block early; without the feature the block is not there.
    #[allow(clippy::needless_return)]
    pub fn encode_state(&self, model: &str, state: &[f32]) -> Result<Vec<f32>, ApiError> {
        #[cfg(feature = "torch")]
        {
            let enc = self.get(model)?;
            let guard = enc
                .lock()
                .map_err(|_| ApiError::Internal("encoder lock poisoned".into()))?;
            return guard.state(state);
        }
        #[cfg(not(feature = "torch"))]
        Err(ApiError::NotImplemented(NO_TORCH.into()))
    }

    /// Encodes a JPEG and a 240·2 action window to the model's scene space.
    #[cfg_attr(not(feature = "torch"), allow(unused_variables))]
    // The `return` ends the torch block early; without the feature the block is not there.
    #[allow(clippy::needless_return)]
    pub fn encode_scene(
        &self,
        model: &str,
        jpeg: &[u8],
        action: &[f32],
    ) -> Result<Vec<f32>, ApiError> {
        #[cfg(feature = "torch")]
        {
            let enc = self.get(model)?;
            let guard = enc
                .lock()
                .map_err(|_| ApiError::Internal("encoder lock poisoned".into()))?;
            return guard.scene(jpeg, action);
        }
        #[cfg(not(feature = "torch"))]
        Err(ApiError::NotImplemented(NO_TORCH.into()))
    }

    #[cfg(feature = "torch")]
    fn get(
        &self,
        model: &str,
    ) -> Result<std::sync::Arc<std::sync::Mutex<torch::Encoder>>, ApiError> {
        let mut cache = self
            .cache
            .lock()
            .map_err(|_| ApiError::Internal("encoder cache lock poisoned".into()))?;
        if let Some(e) = cache.get(model) {
            return Ok(e.clone());
        }
        let enc = std::sync::Arc::new(std::sync::Mutex::new(torch::Encoder::load(
            &self.store,
            model,
        )?));
        cache.insert(model.to_string(), enc.clone());
        Ok(enc)
    }
}

#[cfg(feature = "torch")]
mod torch {
    //! The only code that touches `mcrl_trainer` (and so libtorch).
    use std::path::Path;

    use mcrl_trainer::QueryEncoder;

    use crate::error::ApiError;

    pub struct Encoder(QueryEncoder);

    impl Encoder {
        pub fn load(store: &Path, model: &str) -> Result<Self, ApiError> {
            QueryEncoder::load(store, model, "cpu")
                .map(Self)
                .map_err(|e| match e {
                    // Embeddings without the model that made them: nothing to encode with.
                    mcrl_trainer::TrainError::NoCheckpoint { .. } => ApiError::NotFound(format!(
                        "model '{model}' has embeddings but no trained checkpoint in the \
                         store, so raw windows cannot be encoded: query by `triplet_id` or \
                         `embedding` ({e})"
                    )),
                    e => ApiError::Unavailable(format!(
                        "cannot load the encoders of model '{model}': {e}"
                    )),
                })
        }

        pub fn state(&self, state: &[f32]) -> Result<Vec<f32>, ApiError> {
            self.0
                .encode_state(state)
                .map_err(|e| ApiError::bad(format!("state encoder failed: {e}")))
        }

        pub fn scene(&self, jpeg: &[u8], action: &[f32]) -> Result<Vec<f32>, ApiError> {
            self.0
                .encode_scene(jpeg, action)
                .map_err(|e| ApiError::bad(format!("scene encoder failed: {e}")))
        }
    }
}
