//! `mcrl train`, `mcrl embed` and `mcrl eval`: the training worker. They need libtorch, so they
//! exist only in builds with the `torch` feature (`make build`); other builds say how to get it.

#[cfg(feature = "torch")]
#[path = "train_torch.rs"]
mod imp;

#[cfg(not(feature = "torch"))]
mod imp {
    use std::process::ExitCode;

    pub const MISSING: &str = "this mcrl was built without libtorch, so it cannot train, embed or \
        evaluate; build it with `make build` (which installs libtorch) or \
        `cargo build --release --features torch` with LIBTORCH set";

    #[derive(clap::Args)]
    pub struct TrainArgs {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true, hide = true)]
        rest: Vec<String>,
    }
    #[derive(clap::Args)]
    pub struct EmbedArgs {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true, hide = true)]
        rest: Vec<String>,
    }
    #[derive(clap::Args)]
    pub struct EvalArgs {
        #[arg(trailing_var_arg = true, allow_hyphen_values = true, hide = true)]
        rest: Vec<String>,
    }

    pub fn run_train(_: TrainArgs) -> anyhow::Result<ExitCode> {
        anyhow::bail!(MISSING)
    }
    pub fn run_embed(_: EmbedArgs) -> anyhow::Result<ExitCode> {
        anyhow::bail!(MISSING)
    }
    pub fn run_eval(_: EvalArgs) -> anyhow::Result<ExitCode> {
        anyhow::bail!(MISSING)
    }
}

pub use imp::*;
