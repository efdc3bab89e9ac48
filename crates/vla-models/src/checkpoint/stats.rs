//! Normalization statistics: OpenVLA-OFT / CogACT `dataset_statistics.json` and openpi
//! `assets/<asset_id>/norm_stats.json`, read into the same typed structs; CALVIN's
//! `statistics.yaml` (LLaVA-VLA's proprio normalization).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use yaml_rust2::{Yaml, YamlLoader};

use crate::{Error, Result};

/// The OFT / CogACT statistics file name.
const DATASET_STATISTICS: &str = "dataset_statistics.json";
/// The openpi statistics file name, under `assets/<asset_id>/`.
const NORM_STATS: &str = "norm_stats.json";

/// Per-dimension statistics of one quantity (actions or proprio/state). Each array is optional
/// because the formats differ (openpi has no min/max/mask; CogACT uses only q01/q99/mask); the
/// accessors fail with the file and field named when a needed one is absent.
#[derive(Debug, Clone, PartialEq, Default, Deserialize)]
pub struct NormStats {
    #[serde(default)]
    pub mean: Option<Vec<f64>>,
    #[serde(default)]
    pub std: Option<Vec<f64>>,
    #[serde(default)]
    pub min: Option<Vec<f64>>,
    #[serde(default)]
    pub max: Option<Vec<f64>>,
    #[serde(default)]
    pub q01: Option<Vec<f64>>,
    #[serde(default)]
    pub q99: Option<Vec<f64>>,
    /// Which dimensions are normalized (OFT/CogACT actions); absent = all.
    #[serde(default)]
    pub mask: Option<Vec<bool>>,
    /// File and JSON path, for messages.
    #[serde(skip)]
    source: (PathBuf, String),
}

impl NormStats {
    fn field<'a>(&self, name: &str, v: &'a Option<Vec<f64>>) -> Result<&'a [f64]> {
        v.as_deref().ok_or_else(|| Error::Checkpoint { path: self.source.0.clone(), message: format!("`{}.{name}` is missing", self.source.1) })
    }
    pub fn mean(&self) -> Result<&[f64]> {
        self.field("mean", &self.mean)
    }
    pub fn std(&self) -> Result<&[f64]> {
        self.field("std", &self.std)
    }
    pub fn min(&self) -> Result<&[f64]> {
        self.field("min", &self.min)
    }
    pub fn max(&self) -> Result<&[f64]> {
        self.field("max", &self.max)
    }
    pub fn q01(&self) -> Result<&[f64]> {
        self.field("q01", &self.q01)
    }
    pub fn q99(&self) -> Result<&[f64]> {
        self.field("q99", &self.q99)
    }

    /// The number of dimensions (all present arrays agree; checked on load).
    pub fn dim(&self) -> usize {
        self.arrays().map(|(_, v)| v.len()).chain(self.mask.as_ref().map(Vec::len)).next().unwrap_or(0)
    }

    /// The mask, or all `true` when the file has none.
    pub fn mask_or_all(&self) -> Vec<bool> {
        self.mask.clone().unwrap_or_else(|| vec![true; self.dim()])
    }

    /// Where these statistics come from: (file, JSON path such as `libero_spatial.action`).
    pub fn source(&self) -> (&Path, &str) {
        (&self.source.0, &self.source.1)
    }

    fn arrays(&self) -> impl Iterator<Item = (&'static str, &Vec<f64>)> {
        [("mean", &self.mean), ("std", &self.std), ("min", &self.min), ("max", &self.max), ("q01", &self.q01), ("q99", &self.q99)]
            .into_iter()
            .filter_map(|(n, v)| v.as_ref().map(|v| (n, v)))
    }

    fn finish(mut self, path: &Path, context: String) -> Result<Self> {
        self.source = (path.to_path_buf(), context);
        let dim = self.dim();
        let lens = self.arrays().map(|(n, v)| (n, v.len())).chain(self.mask.as_ref().map(|m| ("mask", m.len())));
        for (name, len) in lens {
            if len != dim {
                return Err(Error::Checkpoint {
                    path: path.to_path_buf(),
                    message: format!("`{}.{name}` has {len} values, other fields have {dim}", self.source.1),
                });
            }
        }
        Ok(self)
    }
}

/// The statistics of one dataset key (OFT/CogACT `unnorm_key`, openpi asset id).
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetStats {
    pub key: String,
    pub action: NormStats,
    /// OFT `proprio`, openpi `state`.
    pub proprio: Option<NormStats>,
    pub num_transitions: Option<u64>,
    pub num_trajectories: Option<u64>,
}

impl DatasetStats {
    /// The proprio statistics, or an error naming the file and key.
    pub fn proprio(&self) -> Result<&NormStats> {
        self.proprio
            .as_ref()
            .ok_or_else(|| Error::Checkpoint { path: self.action.source.0.clone(), message: format!("`{}` has no proprio/state statistics", self.key) })
    }
}

/// `dataset_statistics.json`: `{unnorm_key: {action: {..}, proprio: {..}, num_transitions,
/// num_trajectories}}`.
#[derive(Debug, Clone, PartialEq)]
pub struct DatasetStatistics {
    path: PathBuf,
    entries: BTreeMap<String, DatasetStats>,
}

#[derive(Deserialize)]
struct RawEntry {
    action: NormStats,
    #[serde(default)]
    proprio: Option<NormStats>,
    #[serde(default)]
    num_transitions: Option<serde_json::Value>,
    #[serde(default)]
    num_trajectories: Option<serde_json::Value>,
}

/// Counts are ints, but some writers emit floats or one-element lists.
fn count(v: Option<serde_json::Value>) -> Option<u64> {
    match v? {
        serde_json::Value::Number(n) => n.as_u64().or_else(|| n.as_f64().map(|f| f as u64)),
        serde_json::Value::Array(a) if a.len() == 1 => count(a.into_iter().next()),
        _ => None,
    }
}

impl DatasetStatistics {
    /// Read `path`, or `path/dataset_statistics.json` when `path` is a directory.
    pub fn load(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let path = if path.is_dir() { path.join(DATASET_STATISTICS) } else { path.to_path_buf() };
        let text = std::fs::read_to_string(&path).map_err(|source| Error::Io { path: path.clone(), source })?;
        Self::from_json(&path, &text)
    }

    /// Parse the JSON text of a statistics file (`path` is used in messages).
    pub fn from_json(path: impl AsRef<Path>, text: &str) -> Result<Self> {
        let path = path.as_ref();
        let raw: BTreeMap<String, serde_json::Value> = serde_json::from_str(text).map_err(|source| Error::Json { path: path.to_path_buf(), source })?;
        let mut entries = BTreeMap::new();
        for (key, value) in raw {
            let e: RawEntry =
                serde_json::from_value(value).map_err(|e| Error::Checkpoint { path: path.to_path_buf(), message: format!("entry `{key}`: {e}") })?;
            let stats = DatasetStats {
                action: e.action.finish(path, format!("{key}.action"))?,
                proprio: e.proprio.map(|p| p.finish(path, format!("{key}.proprio"))).transpose()?,
                num_transitions: count(e.num_transitions),
                num_trajectories: count(e.num_trajectories),
                key: key.clone(),
            };
            entries.insert(key, stats);
        }
        if entries.is_empty() {
            return Err(Error::Checkpoint { path: path.to_path_buf(), message: "no dataset entries".into() });
        }
        Ok(Self { path: path.to_path_buf(), entries })
    }

    /// The file read.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The dataset keys, sorted.
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.entries.keys().map(String::as_str)
    }

    /// One key's statistics.
    pub fn get(&self, key: &str) -> Option<&DatasetStats> {
        self.entries.get(key)
    }

    /// The statistics for `unnorm_key`; `None` is allowed only when the file has exactly one key.
    /// Unknown key, or `None` with several → [`Error::Config`] listing the available keys.
    pub fn select(&self, unnorm_key: Option<&str>) -> Result<&DatasetStats> {
        let keys: Vec<&str> = self.keys().collect();
        match unnorm_key {
            Some(k) => {
                self.entries.get(k).ok_or_else(|| Error::Config(format!("unnorm_key `{k}` is not in {}; available keys: {keys:?}", self.path.display())))
            }
            None if self.entries.len() == 1 => {
                Ok(self.entries.values().next().ok_or_else(|| Error::Config(format!("no dataset entries in {}", self.path.display())))?)
            }
            None => Err(Error::Config(format!("{} has several dataset keys; set unnorm_key to one of {keys:?}", self.path.display()))),
        }
    }
}

/// Read an openpi `norm_stats.json` (`{"norm_stats": {"state": {..}, "actions": {..}}}`) into a
/// [`DatasetStats`] (key = the asset directory name, `action` ← `actions`, `proprio` ← `state`).
pub fn load_openpi_norm_stats(path: impl AsRef<Path>) -> Result<DatasetStats> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|source| Error::Io { path: path.to_path_buf(), source })?;
    #[derive(Deserialize)]
    struct File {
        norm_stats: Inner,
    }
    #[derive(Deserialize)]
    struct Inner {
        actions: NormStats,
        #[serde(default)]
        state: Option<NormStats>,
    }
    let f: File = serde_json::from_str(&text).map_err(|source| Error::Json { path: path.to_path_buf(), source })?;
    let key = path.parent().and_then(Path::file_name).map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    Ok(DatasetStats {
        action: f.norm_stats.actions.finish(path, "norm_stats.actions".into())?,
        proprio: f.norm_stats.state.map(|s| s.finish(path, "norm_stats.state".into())).transpose()?,
        num_transitions: None,
        num_trajectories: None,
        key,
    })
}

/// `<checkpoint>/assets/<asset_id>/norm_stats.json`. `None` is allowed only when exactly one
/// asset directory has a `norm_stats.json`; otherwise (or for an unknown id) the error lists them.
pub fn openpi_norm_stats_path(checkpoint_dir: impl AsRef<Path>, asset_id: Option<&str>) -> Result<PathBuf> {
    let assets = checkpoint_dir.as_ref().join("assets");
    let mut ids: Vec<String> = std::fs::read_dir(&assets)
        .map(|rd| rd.filter_map(|e| e.ok()).filter(|e| e.path().join(NORM_STATS).is_file()).map(|e| e.file_name().to_string_lossy().into_owned()).collect())
        .unwrap_or_default();
    ids.sort();
    let dir = checkpoint_dir.as_ref();
    let stats_of = |id: &str| crate::checkpoint::weights::inside(dir, &format!("assets/{id}/{NORM_STATS}"), &assets);
    match asset_id {
        Some(id) if ids.iter().any(|i| i == id) => stats_of(id),
        Some(id) => Err(Error::Config(format!("asset `{id}` has no {NORM_STATS} under {}; available assets: {ids:?}", assets.display()))),
        None if ids.len() == 1 => stats_of(&ids[0]),
        None if ids.is_empty() => Err(Error::Checkpoint { path: assets, message: format!("no `<asset_id>/{NORM_STATS}`") }),
        None => Err(Error::Config(format!("{} has several assets; set the asset id to one of {ids:?}", assets.display()))),
    }
}

/// CALVIN `robot_obs` normalization: the first transform's mean and std.
#[derive(Clone, Debug, PartialEq)]
pub struct RobotObsStats {
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
}

impl RobotObsStats {
    /// Reads `robot_obs[0].mean/std`, `dim` values each, from CALVIN's `statistics.yaml`.
    pub fn load(path: &Path, dim: usize) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|source| Error::Io { path: path.into(), source })?;
        Self::from_yaml(path, &text, dim)
    }

    /// Only `robot_obs` is read, so the other entries may hold anything YAML does (Hydra
    /// `_target_`s, `!!python/...` tags, which the loader keeps as plain nodes).
    fn from_yaml(path: &Path, text: &str, dim: usize) -> Result<Self> {
        let bad = |message: String| Error::Checkpoint { path: path.into(), message };
        let docs = YamlLoader::load_from_str(text).map_err(|e| bad(format!("invalid YAML: {e}")))?;
        let root = docs.first().unwrap_or(&Yaml::BadValue);
        // CALVIN writes a list of transforms (the first normalizes); a bare mapping is taken as is.
        let entry = match &root["robot_obs"] {
            Yaml::Array(items) => items.first(),
            Yaml::BadValue | Yaml::Null => None,
            other => Some(other),
        }
        .ok_or_else(|| bad("no `robot_obs` entry".into()))?;
        let list = |key: &str| -> Result<Vec<f64>> {
            let Yaml::Array(items) = &entry[key] else { return Err(bad(format!("robot_obs[0] has no `{key}: [..]`"))) };
            let number = |v: &Yaml| match v {
                Yaml::Integer(n) => Some(*n as f64),
                v => v.as_f64(),
            };
            items.iter().enumerate().map(|(i, v)| number(v).ok_or_else(|| bad(format!("robot_obs[0].{key}[{i}] is not a number")))).collect()
        };
        let (mean, std) = (list("mean")?, list("std")?);
        if mean.len() != dim || std.len() != dim {
            return Err(bad(format!("robot_obs mean/std need {dim} values, found {}/{}", mean.len(), std.len())));
        }
        Ok(Self { mean, std })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// CALVIN's own layout: flow lists wrapped over lines, ints among the floats, other
    /// observations, and Python tags the reader must step over.
    const CALVIN: &str = "robot_obs:
  - _target_: calvin_models.calvin_agent.utils.transforms.NormalizeVector
    mean: [0.039233, -0.118554, 0.507826,
      1, -0.083069]
    std: [0.150769, 0.1104 , 0.06253 , 2.883517,
      0.126405]
  - !!python/object:calvin.Other {mean: [9, 9]}
scene_obs:
  - _target_: calvin_models.calvin_agent.utils.transforms.NormalizeVector
    mean: !!python/tuple [0.1, 0.2]
act_min_bound: [-1.0, -1.0]
";

    fn parse(text: &str, dim: usize) -> std::result::Result<RobotObsStats, String> {
        RobotObsStats::from_yaml(Path::new("/ckpt/statistics.yaml"), text, dim).map_err(|e| e.to_string())
    }

    #[test]
    fn calvin_statistics_read_the_first_robot_obs_transform() {
        let s = parse(CALVIN, 5).unwrap();
        assert_eq!(s.mean, vec![0.039233, -0.118554, 0.507826, 1.0, -0.083069]);
        assert_eq!(s.std, vec![0.150769, 0.1104, 0.06253, 2.883517, 0.126405]);
        let tagged = "robot_obs:\n  - !!python/object:calvin.NormalizeVector\n    mean: [1, 2]\n    std: [3, 4]\n";
        assert_eq!(parse(tagged, 2).unwrap(), RobotObsStats { mean: vec![1.0, 2.0], std: vec![3.0, 4.0] });
    }

    #[test]
    fn bad_statistics_name_the_file_and_the_key() {
        for (text, want) in [
            ("scene_obs: []\n", "no `robot_obs` entry"),
            ("robot_obs:\n  - mean: [1, 2]\n", "robot_obs[0] has no `std: [..]`"),
            ("robot_obs:\n  - mean: [1, x]\n    std: [1, 2]\n", "robot_obs[0].mean[1] is not a number"),
            ("robot_obs:\n  - mean: [1, 2]\n    std: [1, 2, 3]\n", "need 2 values, found 2/3"),
            ("robot_obs: [1, 2\n", "invalid YAML"),
        ] {
            let e = parse(text, 2).unwrap_err();
            assert!(e.contains("/ckpt/statistics.yaml") && e.contains(want), "{e}");
        }
    }
}
