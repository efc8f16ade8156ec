//! A partial pipeline configuration (`--pipeline-config`, a server's override, a session
//! log's record) laid over a preset's: what the file names changes, everything else keeps the
//! preset's value, so a file that sets only, say, `loop_closure` keeps the preset's steps and
//! final pose refinement. Presets are patches too ([`Preset::patch`](super::Preset::patch)).

use super::PipelineConfig;

/// A JSON object merged over a [`PipelineConfig`]: objects merge key by key, recursively; any
/// other value, `null` and arrays included, replaces the base's (so `"coverage_keyframes":
/// null` turns the coverage test off, as it did in a whole file; unlike RFC 7386, where `null`
/// would delete the key and bring back the default).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "serde_json::Value", into = "serde_json::Value")]
pub struct ConfigPatch(serde_json::Map<String, serde_json::Value>);

/// A patch that is not a JSON object, or that does not give a valid configuration.
#[derive(Debug, thiserror::Error)]
pub enum ConfigPatchError {
    #[error("a pipeline configuration must be a JSON object, not {0}")]
    NotAnObject(&'static str),
    #[error("not a pipeline configuration: {0}")]
    Invalid(#[from] serde_json::Error),
    /// A key no part of the configuration has (a typo would otherwise be ignored): where it
    /// is, and the valid key nearest to it.
    #[error("unknown key `{key}` at line {line} column {column}{}", nearest.as_ref().map(|n| format!(" (did you mean `{n}`?)")).unwrap_or_default())]
    UnknownKey {
        key: String,
        nearest: Option<String>,
        line: usize,
        column: usize,
    },
}

impl ConfigPatchError {
    /// serde's "unknown field `k`, expected one of `a`, `b`" as [`Self::UnknownKey`], with
    /// the expected key nearest to `k`.
    fn from_serde(e: serde_json::Error) -> Self {
        let msg = e.to_string();
        let Some(rest) = msg.strip_prefix("unknown field `") else {
            return Self::Invalid(e);
        };
        let Some((key, expected)) = rest.split_once('`') else {
            return Self::Invalid(e);
        };
        let nearest = expected
            .split('`')
            .skip(1)
            .step_by(2)
            .map(|k| (edit_distance(key, k), k))
            .filter(|(d, k)| *d <= key.len().max(k.len()) / 2)
            .min()
            .map(|(_, k)| k.to_string());
        Self::UnknownKey {
            key: key.to_string(),
            nearest,
            line: e.line(),
            column: e.column(),
        }
    }
}

/// Levenshtein distance between `a` and `b` (by characters).
fn edit_distance(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut diag = row[0];
        row[0] = i + 1;
        for (j, &cb) in b.iter().enumerate() {
            let next = (diag + usize::from(ca != cb))
                .min(row[j] + 1)
                .min(row[j + 1] + 1);
            diag = row[j + 1];
            row[j + 1] = next;
        }
    }
    row[b.len()]
}

impl ConfigPatch {
    /// Parses `text` and checks that it gives a valid configuration (so a wrong type is
    /// reported, with its line and column, when the file is read, not when a session starts).
    pub fn from_json(text: &str) -> Result<Self, ConfigPatchError> {
        let patch = Self::try_from(serde_json::from_str::<serde_json::Value>(text)?)?;
        // Every part of the configuration has defaults, so a partial file parses whole; every
        // part denies keys it does not have.
        serde_json::from_str::<PipelineConfig>(text).map_err(ConfigPatchError::from_serde)?;
        Ok(patch)
    }

    /// A patch that sets every field: applied, it gives `cfg` whatever the base.
    pub fn whole(cfg: &PipelineConfig) -> Self {
        match serde_json::to_value(cfg).expect("a configuration serialises") {
            serde_json::Value::Object(m) => Self(m),
            _ => unreachable!("a configuration serialises to an object"),
        }
    }

    /// `base` with this patch laid over it.
    pub fn apply(&self, base: &PipelineConfig) -> Result<PipelineConfig, ConfigPatchError> {
        let mut merged = serde_json::to_value(base)?;
        for (k, v) in &self.0 {
            merge(&mut merged, k, v);
        }
        Ok(serde_json::from_value(merged)?)
    }
}

fn merge(target: &mut serde_json::Value, key: &str, value: &serde_json::Value) {
    let serde_json::Value::Object(t) = target else {
        unreachable!("merge descends only into objects");
    };
    match (t.get_mut(key), value) {
        (Some(existing @ serde_json::Value::Object(_)), serde_json::Value::Object(patch)) => {
            for (k, v) in patch {
                merge(existing, k, v);
            }
        }
        _ => {
            t.insert(key.to_owned(), value.clone());
        }
    }
}

impl TryFrom<serde_json::Value> for ConfigPatch {
    type Error = ConfigPatchError;

    fn try_from(value: serde_json::Value) -> Result<Self, Self::Error> {
        match value {
            serde_json::Value::Object(m) => Ok(Self(m)),
            serde_json::Value::Null => Err(ConfigPatchError::NotAnObject("null")),
            serde_json::Value::Bool(_) => Err(ConfigPatchError::NotAnObject("a boolean")),
            serde_json::Value::Number(_) => Err(ConfigPatchError::NotAnObject("a number")),
            serde_json::Value::String(_) => Err(ConfigPatchError::NotAnObject("a string")),
            serde_json::Value::Array(_) => Err(ConfigPatchError::NotAnObject("an array")),
        }
    }
}

impl From<ConfigPatch> for serde_json::Value {
    fn from(p: ConfigPatch) -> Self {
        serde_json::Value::Object(p.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Preset;

    /// A typo is an error naming the key, where it is and the key meant (issue 40:
    /// `{"windw": 5}` was accepted and ignored), at the top level and inside a part.
    #[test]
    fn unknown_keys_are_errors_with_the_nearest_key() {
        let e = ConfigPatch::from_json("{\n  \"windw\": 5\n}").unwrap_err();
        match &e {
            ConfigPatchError::UnknownKey {
                key, nearest, line, ..
            } => {
                assert_eq!(
                    (key.as_str(), nearest.as_deref(), *line),
                    ("windw", Some("window"), 2)
                );
            }
            other => panic!("{other}"),
        }
        assert!(e.to_string().contains("did you mean `window`"), "{e}");
        let e = ConfigPatch::from_json(r#"{"optim": {"pose_lrr": 0.1}}"#).unwrap_err();
        assert!(
            e.to_string().contains("`pose_lrr`") && e.to_string().contains("`pose_lr`"),
            "{e}"
        );
        let e = ConfigPatch::from_json(r#"{"zzzzzzzzzz": 1}"#).unwrap_err();
        assert!(
            matches!(e, ConfigPatchError::UnknownKey { nearest: None, .. }),
            "{e}"
        );
        // What the configuration serialises to reads back (no key it writes is unknown).
        let whole = serde_json::to_string(&PipelineConfig::default()).unwrap();
        assert!(ConfigPatch::from_json(&whole).is_ok());
        assert_eq!(edit_distance("windw", "window"), 1);
        assert_eq!(edit_distance("", "abc"), 3);
    }

    /// Every object of the configuration (optional parts switched on, so that they appear)
    /// refuses a key it does not have, naming it, and every one but those whose fields are
    /// all required takes a file that sets one field of it alone (the rest are defaults).
    #[test]
    fn every_part_refuses_unknown_keys_and_takes_one_field_alone() {
        let mut cfg = PipelineConfig {
            backfill_keyframes: Some(Default::default()),
            inject_drift: Some(super::super::DriftInjection { rate: 0.1, seed: 1 }),
            ..Default::default()
        };
        cfg.loop_closure.sparse_init = Some(Default::default());
        let whole = serde_json::to_value(&cfg).unwrap();
        // (path, object) of every object in the configuration, the root included.
        fn objects(
            v: &serde_json::Value,
            path: Vec<String>,
            out: &mut Vec<(Vec<String>, serde_json::Map<String, serde_json::Value>)>,
        ) {
            if let serde_json::Value::Object(m) = v {
                out.push((path.clone(), m.clone()));
                for (k, c) in m {
                    let mut p = path.clone();
                    p.push(k.clone());
                    objects(c, p, out);
                }
            }
        }
        let mut all = Vec::new();
        objects(&whole, Vec::new(), &mut all);
        assert!(all.len() >= 10, "{} objects", all.len());
        // `path` → `{"a": {"b": inner}}`.
        let nest = |path: &[String], inner: serde_json::Value| {
            path.iter()
                .rev()
                .fold(inner, |acc, k| serde_json::json!({ k: acc }))
        };
        let all_required = [vec!["inject_drift".to_string()]];
        for (path, object) in &all {
            let mut typo = object.clone();
            typo.insert("zz_not_a_key".into(), serde_json::json!(1));
            let text = nest(path, serde_json::Value::Object(typo)).to_string();
            match ConfigPatch::from_json(&text) {
                Err(ConfigPatchError::UnknownKey { key, .. }) => {
                    assert_eq!(key, "zz_not_a_key", "at {path:?}")
                }
                other => panic!("an unknown key at {path:?}: {other:?}"),
            }
            if path.is_empty() || all_required.contains(path) {
                continue;
            }
            let (k, v) = object.iter().next().unwrap();
            let text = nest(path, serde_json::json!({ k: v })).to_string();
            if let Err(e) = ConfigPatch::from_json(&text) {
                panic!("`{k}` alone at {path:?}: {e}");
            }
        }
    }

    /// What a file leaves out keeps the preset's value: a file that only turns loop closure
    /// off keeps the monocular fast preset's steps and final pose refinement.
    #[test]
    fn a_partial_file_keeps_what_the_preset_set() {
        let (preset, _) = Preset::Fast.configure_size(640, 480);
        assert!(preset.final_pose_refinement && preset.final_iterations > 0);
        let patch = ConfigPatch::from_json(
            r#"{"loop_closure":{"enabled":false},"optim":{"pose_lr":0.002},"window":5}"#,
        )
        .unwrap();
        let cfg = patch.apply(&preset).unwrap();
        assert!(!cfg.loop_closure.enabled);
        assert_eq!(cfg.window, 5);
        assert_eq!(cfg.optim.pose_lr, 0.002);
        // Siblings of a patched field inside a nested object are the preset's.
        assert_eq!(
            cfg.optim.iterations_per_keyframe,
            preset.optim.iterations_per_keyframe
        );
        assert_eq!(
            cfg.loop_closure.global_steps_max,
            preset.loop_closure.global_steps_max
        );
        assert!(cfg.final_pose_refinement);
        assert_eq!(cfg.final_iterations, preset.final_iterations);
        assert_eq!(cfg.final_pose_lr, preset.final_pose_lr);
        // Nothing else moved.
        let mut expect = preset.clone();
        expect.loop_closure.enabled = false;
        expect.optim.pose_lr = 0.002;
        expect.window = 5;
        assert_eq!(
            serde_json::to_value(&cfg).unwrap(),
            serde_json::to_value(&expect).unwrap()
        );
    }

    /// `null` turns an optional part off (it does not bring the default back), and a whole
    /// configuration applied over anything gives itself (old session logs hold whole ones).
    #[test]
    fn null_clears_and_a_whole_configuration_replaces() {
        let base = PipelineConfig::default();
        assert!(base.coverage_keyframes.is_some());
        let off = ConfigPatch::from_json(r#"{"coverage_keyframes":null,"final_pose_lr":0.001}"#)
            .unwrap()
            .apply(&base)
            .unwrap();
        assert!(off.coverage_keyframes.is_none());
        assert_eq!(off.final_pose_lr, Some(0.001));
        let back = ConfigPatch::from_json(r#"{"final_pose_lr":null}"#)
            .unwrap()
            .apply(&off)
            .unwrap();
        assert_eq!(back.final_pose_lr, None);

        let (preset, _) = Preset::Fast.configure_size(640, 480);
        let whole = ConfigPatch::whole(&off);
        assert!(ConfigPatch::from_json(&serde_json::to_string(&whole).unwrap()).is_ok());
        assert_eq!(
            serde_json::to_value(whole.apply(&preset).unwrap()).unwrap(),
            serde_json::to_value(&off).unwrap()
        );
        // As a server's override and a session log carry it.
        let value = serde_json::to_value(&whole).unwrap();
        assert_eq!(serde_json::from_value::<ConfigPatch>(value).unwrap(), whole);
        assert!(serde_json::from_value::<ConfigPatch>(serde_json::json!(3)).is_err());
    }

    /// A file that is no object, or whose values have the wrong type, is refused when read,
    /// with a message that says so.
    #[test]
    fn a_bad_file_is_refused_when_read() {
        let e = ConfigPatch::from_json("[1, 2]").unwrap_err();
        assert!(e.to_string().contains("JSON object, not an array"), "{e}");
        let e = ConfigPatch::from_json(r#"{"window":"eight"}"#).unwrap_err();
        assert!(
            e.to_string().contains("not a pipeline configuration"),
            "{e}"
        );
        let e = ConfigPatch::from_json(r#"{"optim":{"pose_lr":"fast"}}"#).unwrap_err();
        assert!(
            e.to_string().contains("not a pipeline configuration"),
            "{e}"
        );
        assert!(ConfigPatch::from_json("{").is_err());
        assert!(ConfigPatch::from_json("{}").is_ok());
    }
}
