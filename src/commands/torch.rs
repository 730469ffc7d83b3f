//! The subcommands that need libtorch: the table that `mcrl` routes by and lists in its help.
//!
//! `mcrl` does not link libtorch, so it starts in milliseconds; the commands below live in a
//! second binary, `mcrl-train` (built with the `torch` feature, installed next to `mcrl`), which
//! `mcrl` execs with the same arguments. The user only ever types `mcrl`: `mcrl --help` lists
//! these commands with the text below, and `mcrl train --help` shows `mcrl-train`'s full help.
//!
//! To add a libtorch subcommand: add a line to [`TORCH_COMMANDS`] and the variant to the
//! `LibtorchCommand` enum of `src/bin/mcrl-train.rs`; a test there checks that the two agree.

/// A subcommand that runs in `mcrl-train`.
pub struct TorchCommand {
    pub name: &'static str,
    /// One line for `mcrl --help` (the same as `mcrl-train`'s).
    pub about: &'static str,
    /// Runs in `mcrl-train` only in builds with libtorch; without it, `mcrl` runs it itself
    /// (`serve`: everything but queries that need a model's encoders).
    pub optional: bool,
}

/// Every subcommand of `mcrl-train`.
pub const TORCH_COMMANDS: &[TorchCommand] = &[
    TorchCommand {
        name: "train",
        about:
            "Pretrain the three MCRL4OR encoders on the store's triplets and write embeddings back",
        optional: false,
    },
    TorchCommand {
        name: "embed",
        about: "Write embeddings/model=<id>/ for every triplet with an existing checkpoint",
        optional: false,
    },
    TorchCommand {
        name: "eval",
        about: "Measure a model: rank-k cross-modal retrieval on the test split (SPEC §7)",
        optional: false,
    },
    TorchCommand {
        name: "dynamics",
        about: "Dynamics prediction (the paper's Task 2, Table 2): train and evaluate predictors",
        optional: false,
    },
    TorchCommand {
        name: "segment",
        about: "Freespace segmentation (the paper's Task 3, Table 3): train and evaluate OFF-Net on ORFD-layout data",
        optional: false,
    },
    TorchCommand {
        name: "serve",
        about: "Serve kNN cross-modal retrieval and read-only SQL over the store",
        optional: true,
    },
];

/// The one-line help of a libtorch subcommand, for `mcrl-train`'s own definitions.
pub fn about(name: &str) -> &'static str {
    TORCH_COMMANDS
        .iter()
        .find(|c| c.name == name)
        .map_or("", |c| c.about)
}
