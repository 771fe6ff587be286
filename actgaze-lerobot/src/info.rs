//! `meta/info.json`: the dataset's version, fps, path templates and features, read with every
//! missing or mistyped key named.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::Value;

use crate::error::{LeRobotError, Result};

/// One entry of `info.json`'s `features`.
#[derive(Debug, Clone, PartialEq)]
pub struct Feature {
    /// `float32`, `int64`, `video`, `image`, `string`, ...
    pub dtype: String,
    /// The per-frame shape (`[1]` for a scalar, `[height, width, channels]` for a video).
    pub shape: Vec<usize>,
    /// `names` as written (a list of names, a dict, or null).
    pub names: Value,
}

/// The parts of `info.json` a reader needs.
#[derive(Debug, Clone, PartialEq)]
pub struct Info {
    /// The file (named in errors).
    pub path: PathBuf,
    /// `codebase_version`.
    pub codebase_version: String,
    /// `fps`.
    pub fps: f64,
    /// `robot_type` (null for none).
    pub robot_type: Option<String>,
    /// `data_path`, e.g. `data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet`.
    pub data_path: String,
    /// `video_path`, e.g. `videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4`.
    pub video_path: Option<String>,
    /// `features`, by key.
    pub features: BTreeMap<String, Feature>,
    /// `total_episodes`.
    pub total_episodes: usize,
    /// `total_frames`.
    pub total_frames: usize,
    /// The `actgaze` block that our writer adds (task, seed, simulator settings), if any.
    pub actgaze: Option<Value>,
}

fn get<'a>(path: &Path, v: &'a Value, key: &str) -> Result<&'a Value> {
    v.get(key).ok_or_else(|| LeRobotError::MissingKey {
        path: path.to_path_buf(),
        key: key.to_string(),
    })
}

fn typed<T>(path: &Path, key: &str, v: Option<T>, want: &str) -> Result<T> {
    v.ok_or_else(|| LeRobotError::field(path, key, format!("expected {want}")))
}

impl Info {
    /// Reads and checks `info.json` at `path`: the version first (another `codebase_version`
    /// is refused), then `fps`, the path templates and every feature's `dtype` and `shape`.
    ///
    /// # Errors
    /// [`LeRobotError::Version`], [`LeRobotError::MissingKey`] and [`LeRobotError::Field`]
    /// naming the file and key; I/O and JSON errors naming the file.
    pub fn read(path: &Path) -> Result<Info> {
        let text = std::fs::read_to_string(path).map_err(|e| LeRobotError::io("read", path, e))?;
        let v: Value = serde_json::from_str(&text).map_err(|e| LeRobotError::Json {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        Info::from_value(path, &v)
    }

    /// [`Info::read`] on a parsed value.
    ///
    /// # Errors
    /// As [`Info::read`].
    pub fn from_value(path: &Path, v: &Value) -> Result<Info> {
        let version = get(path, v, "codebase_version")?;
        let version = typed(path, "codebase_version", version.as_str(), "a string")?;
        if version != crate::CODEBASE_VERSION {
            return Err(LeRobotError::Version {
                path: path.to_path_buf(),
                found: version.to_string(),
                expected: crate::CODEBASE_VERSION,
            });
        }
        let fps = typed(path, "fps", get(path, v, "fps")?.as_f64(), "a number")?;
        if !(fps.is_finite() && fps > 0.0) {
            return Err(LeRobotError::field(
                path,
                "fps",
                format!("{fps} is not > 0"),
            ));
        }
        let data_path = typed(
            path,
            "data_path",
            get(path, v, "data_path")?.as_str(),
            "a string",
        )?
        .to_string();
        let video_path = match v.get("video_path") {
            None | Some(Value::Null) => None,
            Some(p) => Some(typed(path, "video_path", p.as_str(), "a string")?.to_string()),
        };
        let count = |key: &str| -> Result<usize> {
            let n = get(path, v, key)?;
            typed(path, key, n.as_u64(), "a non-negative integer").map(|n| n as usize)
        };
        let total_episodes = count("total_episodes")?;
        let total_frames = count("total_frames")?;
        let robot_type = v
            .get("robot_type")
            .and_then(Value::as_str)
            .map(str::to_string);
        let feats = get(path, v, "features")?;
        let feats = typed(path, "features", feats.as_object(), "an object")?;
        let mut features = BTreeMap::new();
        for (key, f) in feats {
            let field = |k: &str| format!("features.{key}.{k}");
            let dtype = f.get("dtype").ok_or_else(|| LeRobotError::MissingKey {
                path: path.to_path_buf(),
                key: field("dtype"),
            })?;
            let dtype = typed(path, &field("dtype"), dtype.as_str(), "a string")?.to_string();
            let shape = f.get("shape").ok_or_else(|| LeRobotError::MissingKey {
                path: path.to_path_buf(),
                key: field("shape"),
            })?;
            let shape = typed(
                path,
                &field("shape"),
                shape.as_array(),
                "a list of integers",
            )?
            .iter()
            .map(|d| d.as_u64().map(|d| d as usize))
            .collect::<Option<Vec<_>>>();
            let shape = typed(path, &field("shape"), shape, "a list of integers")?;
            features.insert(
                key.clone(),
                Feature {
                    dtype,
                    shape,
                    names: f.get("names").cloned().unwrap_or(Value::Null),
                },
            );
        }
        Ok(Info {
            path: path.to_path_buf(),
            codebase_version: version.to_string(),
            fps,
            robot_type,
            data_path,
            video_path,
            features,
            total_episodes,
            total_frames,
            actgaze: v.get("actgaze").cloned(),
        })
    }

    /// The feature `key`.
    ///
    /// # Errors
    /// [`LeRobotError::MissingKey`] naming `features.<key>`.
    pub fn feature(&self, key: &str) -> Result<&Feature> {
        self.features
            .get(key)
            .ok_or_else(|| LeRobotError::MissingKey {
                path: self.path.clone(),
                key: format!("features.{key}"),
            })
    }

    /// The keys of the video features.
    pub fn video_keys(&self) -> Vec<String> {
        self.features
            .iter()
            .filter(|(_, f)| f.dtype == "video")
            .map(|(k, _)| k.clone())
            .collect()
    }

    /// The keys of the image features (`dtype = "image"`: PNG or JPEG bytes in the data
    /// files, what LeRobot writes with `use_videos=False`).
    pub fn image_keys(&self) -> Vec<String> {
        self.features
            .iter()
            .filter(|(_, f)| f.dtype == "image")
            .map(|(k, _)| k.clone())
            .collect()
    }

    /// The width `n` of the vector feature `key` (`shape = [n]`, `n >= 1`) of a float dtype.
    ///
    /// # Errors
    /// [`LeRobotError::MissingKey`] for no such feature, [`LeRobotError::Field`] naming
    /// `features.<key>.dtype` for another dtype and `features.<key>.shape` for a shape that is
    /// not one-dimensional (`[]`, `[7, 2]`) or is empty (`[0]`).
    pub fn vector_width(&self, key: &str) -> Result<usize> {
        let f = self.feature(key)?;
        if f.dtype != "float32" && f.dtype != "float64" {
            return Err(LeRobotError::field(
                &self.path,
                format!("features.{key}.dtype"),
                format!("{}, expected float32 (or float64)", f.dtype),
            ));
        }
        match f.shape.as_slice() {
            [0] => Err(LeRobotError::field(
                &self.path,
                format!("features.{key}.shape"),
                "[0]: an empty vector, expected at least one value",
            )),
            [n] => Ok(*n),
            other => Err(LeRobotError::field(
                &self.path,
                format!("features.{key}.shape"),
                format!("{other:?}, expected one dimension [n]"),
            )),
        }
    }
}

impl Feature {
    /// The `width` dimension names of a vector feature: `names` as a list of `width` strings,
    /// or a one-entry object holding such a list (`{"motors": [...]}`, as some LeRobot
    /// datasets write); otherwise `<key>.0`, `<key>.1`, ...
    pub fn vector_names(&self, key: &str, width: usize) -> Vec<String> {
        let list = match &self.names {
            Value::Object(m) if m.len() == 1 => m.values().next(),
            v => Some(v),
        };
        let names: Option<Vec<String>> = list
            .and_then(Value::as_array)
            .filter(|a| a.len() == width)
            .and_then(|a| a.iter().map(|n| n.as_str().map(str::to_string)).collect());
        names.unwrap_or_else(|| (0..width).map(|i| format!("{key}.{i}")).collect())
    }
}

/// Fills LeRobot's path templates: `{chunk_index:03d}`, `{file_index:03d}`, `{video_key}`.
pub fn fill_template(template: &str, video_key: &str, chunk: i64, file: i64) -> String {
    template
        .replace("{video_key}", video_key)
        .replace("{chunk_index:03d}", &format!("{chunk:03}"))
        .replace("{file_index:03d}", &format!("{file:03}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vector_names_come_from_a_list_or_a_one_entry_object_or_are_numbered() {
        let feature = |names: Value| Feature {
            dtype: "float32".into(),
            shape: vec![2],
            names,
        };
        let listed = feature(serde_json::json!(["shoulder", "gripper"]));
        assert_eq!(listed.vector_names("s", 2), ["shoulder", "gripper"]);
        let nested = feature(serde_json::json!({"motors": ["shoulder", "gripper"]}));
        assert_eq!(nested.vector_names("s", 2), ["shoulder", "gripper"]);
        for other in [
            Value::Null,
            serde_json::json!(["only one"]),
            serde_json::json!([1, 2]),
        ] {
            assert_eq!(feature(other).vector_names("s", 2), ["s.0", "s.1"]);
        }
    }

    #[test]
    fn templates_fill_like_python_format() {
        assert_eq!(
            fill_template(crate::DATA_PATH, "", 0, 7),
            "data/chunk-000/file-007.parquet"
        );
        assert_eq!(
            fill_template(crate::VIDEO_PATH, "observation.images.head", 12, 3),
            "videos/observation.images.head/chunk-012/file-003.mp4"
        );
    }
}
