//! The shared vocabulary of mcrl: the 27 channels of a 40 Hz frame, the synchronisation and
//! triplet constants, the topic maps that say where each channel comes from, and the Arrow
//! schemas of the store's tables. Every other crate speaks in these terms; this one depends on
//! nothing of ours (SPEC §2, §4, §5).

pub mod channels;
pub mod tables;
pub mod topics;

pub use channels::{Channel, Upsampling, CHANNELS, N_CHANNELS};
pub use topics::{ChannelSource, TopicMap, TopicMapError};
