//! mcrl-segment: off-road freespace segmentation, the paper's Task 3 (MCRL4OR §4.2, Table 3;
//! SPEC §9): OFF-Net's encoder-decoder on the trainer's Swin-T, trained and evaluated on data
//! in ORFD's layout, with the backbone started from a trained MCRL4OR vision encoder, from
//! ImageNet weights or from random weights.
//!
//! - [`orfd`]: ORFD's layout (images, `_fillcolor` labels, dense depth, intrinsics).
//! - [`normal`]: surface normals from depth (OFF-Net's second input).
//! - [`model`]: the network; [`init`]: where its backbone starts.
//! - [`train()`] and [`evaluate`]: the two commands, writing `segmentation/model=<id>/`
//!   ([`folder`]).
//! - [`metrics`]: accuracy, precision, recall, F-score and IoU of the traversable class.

pub mod data;
pub mod error;
pub mod eval;
pub mod folder;
pub mod init;
pub mod metrics;
pub mod model;
pub mod normal;
pub mod orfd;
pub mod train;

pub use error::SegError;
pub use eval::{evaluate, load_network, table, SegEvalConfig, SegEvalReport};
pub use init::Init;
pub use metrics::{Confusion, Metrics};
pub use model::{SegNet, SegNetConfig};
pub use train::{train, NormalInput, OptimizerKind, SegTrainConfig, SegTrainReport};
