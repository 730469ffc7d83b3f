//! Buffers 40 Hz frames into Arrow batches of the `frames` table (invalid frames, and the
//! channels the topic map leaves out, as nulls).

use std::sync::Arc;

use arrow::array::{ArrayRef, Float32Builder, Int64Builder, RecordBatch, StringArray};
use mcrl_schemas::channels::{
    channel_index, CH_BRAKE_ON, CH_CTRL_BRAKE, CH_CTRL_THROTTLE, CH_THROTTLE_ON, N_CHANNELS,
};
use mcrl_schemas::tables::frames_schema;

use crate::sync::Frame;

/// Rows per frames batch handed to the Parquet writer.
pub const FRAMES_BATCH_ROWS: usize = 8192;

pub struct FramesBatcher {
    log_id: String,
    t_ns: Int64Builder,
    channels: Vec<Float32Builder>,
    /// Channels with no source (and the flags derived from them): always null.
    absent: [bool; N_CHANNELS],
    rows: usize,
}

impl FramesBatcher {
    /// `absent`: the channels the topic map leaves out.
    pub fn new(log_id: &str, absent: &[&str]) -> FramesBatcher {
        let mut mask = [false; N_CHANNELS];
        for index in absent.iter().filter_map(|name| channel_index(name)) {
            mask[index] = true;
        }
        mask[CH_BRAKE_ON] |= mask[CH_CTRL_BRAKE];
        mask[CH_THROTTLE_ON] |= mask[CH_CTRL_THROTTLE];
        FramesBatcher {
            log_id: log_id.to_string(),
            t_ns: Int64Builder::with_capacity(FRAMES_BATCH_ROWS),
            channels: (0..N_CHANNELS)
                .map(|_| Float32Builder::with_capacity(FRAMES_BATCH_ROWS))
                .collect(),
            absent: mask,
            rows: 0,
        }
    }

    pub fn push(&mut self, frame: &Frame) {
        self.t_ns.append_value(frame.t_ns);
        let channels = self.channels.iter_mut().zip(frame.values).zip(self.absent);
        for ((builder, v), absent) in channels {
            if frame.valid && !absent {
                builder.append_value(v);
            } else {
                builder.append_null();
            }
        }
        self.rows += 1;
    }

    pub fn is_full(&self) -> bool {
        self.rows >= FRAMES_BATCH_ROWS
    }

    pub fn is_empty(&self) -> bool {
        self.rows == 0
    }

    /// Takes the buffered rows as a batch.
    pub fn take(&mut self) -> Result<RecordBatch, arrow::error::ArrowError> {
        let mut columns: Vec<ArrayRef> = vec![
            Arc::new(StringArray::from_iter_values(std::iter::repeat_n(
                self.log_id.as_str(),
                self.rows,
            ))),
            Arc::new(self.t_ns.finish()),
        ];
        for builder in &mut self.channels {
            columns.push(Arc::new(builder.finish()));
        }
        self.rows = 0;
        RecordBatch::try_new(frames_schema(), columns)
    }
}
