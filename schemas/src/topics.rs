//! Topic maps: which topic and field of a log feeds each frame channel, with alternatives,
//! read from TOML. The TartanDrive map is built in (`maps/tartandrive.toml`).

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::channels::{Upsampling, CHANNELS};

/// The TOML text of the built-in TartanDrive map.
pub const TARTANDRIVE_TOML: &str = include_str!("../maps/tartandrive.toml");

#[derive(Debug, thiserror::Error)]
pub enum TopicMapError {
    #[error("cannot read topic map {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("topic map {origin} is not valid TOML for a topic map: {message}")]
    Parse { origin: String, message: String },
    #[error("topic map {origin} names `{channel}`, which is not one of the 27 frame channels")]
    UnknownChannel { origin: String, channel: String },
    #[error("topic map {origin} maps derived channel `{channel}`; brake_on and throttle_on are computed, not read")]
    DerivedChannel { origin: String, channel: String },
    #[error("topic map {origin}: channel `{channel}` has no sources")]
    NoSources { origin: String, channel: String },
    #[error("topic map {origin}: channel `{channel}` uses upsampling {upsampling:?}, which only quaternion channels may use")]
    BadUpsampling {
        origin: String,
        channel: String,
        upsampling: Upsampling,
    },
    #[error("topic map {origin} has a [camera] table with no sources (leave [camera] out for logs without a camera)")]
    NoCamera { origin: String },
    #[error("topic map {origin} reads no channel at all")]
    NoChannels { origin: String },
}

/// One place a channel can be read from.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FieldSource {
    pub topic: String,
    pub field: String,
}

/// How one channel is obtained.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChannelSource {
    /// Tried in order; the first topic present in the log wins.
    pub sources: Vec<FieldSource>,
    /// Defaults to the contract's upsampling of the channel.
    #[serde(default)]
    pub upsampling: Option<Upsampling>,
    /// Subtract the first sample of the log (odometry positions).
    #[serde(default)]
    pub relative: bool,
}

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct CameraTopic {
    pub topic: String,
}

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSource {
    pub sources: Vec<CameraTopic>,
}

/// A validated topic map. Channels it leaves out are *absent* (null in `frames`, SPEC §11);
/// without `[camera]` a log gives frames and no triplets.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TopicMap {
    #[serde(default)]
    pub name: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<CameraSource>,
    pub channels: BTreeMap<String, ChannelSource>,
}

impl TopicMap {
    /// The built-in TartanDrive map.
    pub fn tartandrive() -> TopicMap {
        // The embedded file is checked by a unit test, so this cannot fail at run time.
        match TopicMap::from_toml(TARTANDRIVE_TOML, "built-in tartandrive") {
            Ok(map) => map,
            Err(e) => panic!("the built-in topic map is broken: {e}"),
        }
    }

    pub fn from_file(path: &Path) -> Result<TopicMap, TopicMapError> {
        let text = std::fs::read_to_string(path).map_err(|source| TopicMapError::Read {
            path: path.display().to_string(),
            source,
        })?;
        TopicMap::from_toml(&text, &path.display().to_string())
    }

    pub fn from_toml(text: &str, origin: &str) -> Result<TopicMap, TopicMapError> {
        let map: TopicMap = toml::from_str(text).map_err(|e| TopicMapError::Parse {
            origin: origin.to_string(),
            message: e.to_string(),
        })?;
        map.validate(origin)?;
        Ok(map)
    }

    fn validate(&self, origin: &str) -> Result<(), TopicMapError> {
        let err_channel = |channel: &str| channel.to_string();
        for (name, source) in &self.channels {
            let Some(channel) = CHANNELS.iter().find(|c| c.name == name) else {
                return Err(TopicMapError::UnknownChannel {
                    origin: origin.into(),
                    channel: err_channel(name),
                });
            };
            if channel.upsampling == Upsampling::Derived {
                return Err(TopicMapError::DerivedChannel {
                    origin: origin.into(),
                    channel: err_channel(name),
                });
            }
            if source.sources.is_empty() {
                return Err(TopicMapError::NoSources {
                    origin: origin.into(),
                    channel: err_channel(name),
                });
            }
            let upsampling = source.upsampling.unwrap_or(channel.upsampling);
            let is_quat = channel.upsampling == Upsampling::Nlerp;
            if upsampling == Upsampling::Derived || (upsampling == Upsampling::Nlerp) != is_quat {
                return Err(TopicMapError::BadUpsampling {
                    origin: origin.into(),
                    channel: err_channel(name),
                    upsampling,
                });
            }
        }
        if self.channels.is_empty() {
            return Err(TopicMapError::NoChannels {
                origin: origin.into(),
            });
        }
        if self.camera.as_ref().is_some_and(|c| c.sources.is_empty()) {
            return Err(TopicMapError::NoCamera {
                origin: origin.into(),
            });
        }
        Ok(())
    }

    /// The camera topics, in order of preference; empty for a map without `[camera]`.
    pub fn camera_sources(&self) -> &[CameraTopic] {
        self.camera.as_ref().map_or(&[], |c| c.sources.as_slice())
    }

    /// The non-derived channels the map leaves out, in frame order.
    pub fn absent_channels(&self) -> Vec<&'static str> {
        CHANNELS
            .iter()
            .filter(|c| c.upsampling != Upsampling::Derived && !self.channels.contains_key(c.name))
            .map(|c| c.name)
            .collect()
    }

    /// The source of a (non-derived) channel.
    pub fn channel(&self, name: &str) -> Option<&ChannelSource> {
        self.channels.get(name)
    }

    /// The upsampling in force for a channel.
    pub fn upsampling(&self, name: &str) -> Upsampling {
        let default = CHANNELS
            .iter()
            .find(|c| c.name == name)
            .map(|c| c.upsampling)
            .unwrap_or(Upsampling::Linear);
        self.channels
            .get(name)
            .and_then(|s| s.upsampling)
            .unwrap_or(default)
    }

    /// Every topic the map can read from, camera included.
    pub fn all_topics(&self) -> Vec<String> {
        let mut topics: Vec<String> = self
            .channels
            .values()
            .flat_map(|s| s.sources.iter().map(|f| f.topic.clone()))
            .chain(self.camera_sources().iter().map(|c| c.topic.clone()))
            .collect();
        topics.sort();
        topics.dedup();
        topics
    }

    /// The map as TOML (stored in Parquet metadata so a store says how it was made).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_map_is_valid_and_complete() {
        let map = TopicMap::from_toml(TARTANDRIVE_TOML, "builtin").unwrap();
        assert_eq!(map.channels.len(), 25);
        assert_eq!(map.upsampling("throttle_cmd"), Upsampling::ZeroOrderHold);
        assert_eq!(map.upsampling("quat_w"), Upsampling::Nlerp);
        assert!(map.channel("pos_x").unwrap().relative);
        assert_eq!(
            map.channel("throttle_cmd").unwrap().sources[1].topic,
            "/cmd_vel"
        );
        assert!(map.all_topics().contains(&"/wheel_rpm".to_string()));
        let again = TopicMap::from_toml(&map.to_toml(), "roundtrip").unwrap();
        assert_eq!(again, map);
    }

    #[test]
    fn errors_name_the_problem() {
        let mut text = TARTANDRIVE_TOML.replace("rpm_rr = ", "rpm_zz = ");
        let err = TopicMap::from_toml(&text, "m.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains("rpm_zz"), "{err}");
        text = TARTANDRIVE_TOML.replace(
            "gyro_x = { sources",
            "gyro_x = { upsampling = \"nlerp\", sources",
        );
        let err = TopicMap::from_toml(&text, "m.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains("gyro_x"), "{err}");
        let partial = "[channels]\ngyro_x = { sources = [{ topic = \"/imu\", field = \"angular_velocity.x\" }] }\n";
        let map = TopicMap::from_toml(partial, "partial.toml").unwrap();
        assert!(map.camera_sources().is_empty());
        assert_eq!(map.absent_channels().len(), 24);
        assert!(!map.absent_channels().contains(&"gyro_x"));
        let err = TopicMap::from_toml("[channels]\n", "empty.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains("no channel"), "{err}");
        let err = TopicMap::from_toml("camera = 3", "m.toml")
            .unwrap_err()
            .to_string();
        assert!(err.contains("m.toml"), "{err}");
    }
}
