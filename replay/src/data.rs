//! Scenario data that users edit: surface forms for interface randomization
//! and SimUser paraphrase templates, one TOML file per scenario under
//! `data/scenarios/`. The files are embedded at build time; `Data::parse`
//! takes edited copies and reports errors with the file and line.

use std::collections::BTreeMap;
use std::sync::OnceLock;

use magma_schemas::ScenarioId;
use serde::Deserialize;

use crate::rng::Rng;

#[derive(Clone, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ToolSurfaceData {
    #[serde(default)]
    pub names: Vec<String>,
    #[serde(default)]
    pub descriptions: Vec<String>,
    /// canonical parameter name -> alternative surface names
    #[serde(default)]
    pub params: BTreeMap<String, Vec<String>>,
}

#[derive(Clone, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SurfaceData {
    #[serde(default)]
    pub tools: BTreeMap<String, ToolSurfaceData>,
    #[serde(default)]
    pub attributes: BTreeMap<String, Vec<String>>,
    /// canonical entity name -> alternative surface forms
    #[serde(default)]
    pub names: BTreeMap<String, Vec<String>>,
}

#[derive(Clone, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioData {
    #[serde(default)]
    pub surface: SurfaceData,
    /// request kind -> paraphrases with `{var}` placeholders
    #[serde(default)]
    pub templates: BTreeMap<String, Vec<String>>,
    #[serde(skip)]
    pub file: String,
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DataError {
    #[error("{file}:{line}: {message}")]
    Parse { file: String, line: usize, message: String },
    #[error("{file}: no template `{key}`")]
    MissingTemplate { file: String, key: String },
    #[error("{file}: template `{key}` uses `{{{var}}}`, which this request does not provide")]
    UnknownVariable { file: String, key: String, var: String },
    #[error("scenario {scenario} has no task block {variant:?} (blocks: {known})")]
    UnknownVariant { scenario: String, variant: String, known: String },
    #[error("no data file for scenario {0}")]
    MissingScenario(String),
}

impl ScenarioData {
    /// One paraphrase of `key`, drawn from `rng`, with `vars` substituted.
    pub fn render(&self, key: &str, vars: &[(&str, String)], rng: &mut Rng) -> Result<String, DataError> {
        let options = self
            .templates
            .get(key)
            .filter(|v| !v.is_empty())
            .ok_or_else(|| DataError::MissingTemplate { file: self.file.clone(), key: key.to_string() })?;
        let template = rng.pick(options);
        substitute(template, vars).map_err(|var| DataError::UnknownVariable {
            file: self.file.clone(),
            key: key.to_string(),
            var,
        })
    }

    /// The first template of `key`: the canonical wording used by presets.
    pub fn render_first(&self, key: &str, vars: &[(&str, String)]) -> Result<String, DataError> {
        let options = self
            .templates
            .get(key)
            .filter(|v| !v.is_empty())
            .ok_or_else(|| DataError::MissingTemplate { file: self.file.clone(), key: key.to_string() })?;
        substitute(&options[0], vars).map_err(|var| DataError::UnknownVariable {
            file: self.file.clone(),
            key: key.to_string(),
            var,
        })
    }
}

fn substitute(template: &str, vars: &[(&str, String)]) -> Result<String, String> {
    let mut out = String::with_capacity(template.len() + 16);
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let after = &rest[open + 1..];
        let Some(close) = after.find('}') else {
            out.push_str(&rest[open..]);
            return Ok(out);
        };
        let name = &after[..close];
        match vars.iter().find(|(k, _)| *k == name) {
            Some((_, v)) => out.push_str(v),
            None => return Err(name.to_string()),
        }
        rest = &after[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

/// All scenario data, keyed by scenario.
#[derive(Clone, Debug, Default)]
pub struct Data {
    pub scenarios: BTreeMap<ScenarioId, ScenarioData>,
}

const EMBEDDED: &[(ScenarioId, &str, &str)] = &[
    (
        ScenarioId::WarehouseSorting,
        "data/scenarios/warehouse_sorting.toml",
        include_str!("../../data/scenarios/warehouse_sorting.toml"),
    ),
    (ScenarioId::MakeCoffee, "data/scenarios/make_coffee.toml", include_str!("../../data/scenarios/make_coffee.toml")),
    (
        ScenarioId::ColorSorting,
        "data/scenarios/color_sorting.toml",
        include_str!("../../data/scenarios/color_sorting.toml"),
    ),
    (ScenarioId::Laundry, "data/scenarios/laundry.toml", include_str!("../../data/scenarios/laundry.toml")),
    (ScenarioId::Delivery, "data/scenarios/delivery.toml", include_str!("../../data/scenarios/delivery.toml")),
    (
        ScenarioId::PressButton,
        "data/scenarios/press_button.toml",
        include_str!("../../data/scenarios/press_button.toml"),
    ),
    (ScenarioId::Sorting, "data/scenarios/sorting.toml", include_str!("../../data/scenarios/sorting.toml")),
];

impl Data {
    /// The data shipped in `data/scenarios/`, parsed once.
    pub fn embedded() -> &'static Data {
        static DATA: OnceLock<Data> = OnceLock::new();
        DATA.get_or_init(|| {
            let files: Vec<(ScenarioId, String, String)> =
                EMBEDDED.iter().map(|(s, f, t)| (*s, f.to_string(), t.to_string())).collect();
            Data::parse(&files).unwrap_or_else(|e| panic!("embedded scenario data is malformed: {e}"))
        })
    }

    /// Parses `(scenario, file name, text)` triples; the first malformed file
    /// is reported with its line.
    pub fn parse(files: &[(ScenarioId, String, String)]) -> Result<Data, DataError> {
        let mut scenarios = BTreeMap::new();
        for (id, file, text) in files {
            let mut d = parse_scenario_file(file, text)?;
            d.file = file.clone();
            scenarios.insert(*id, d);
        }
        Ok(Data { scenarios })
    }

    /// The embedded file names, for tools that load edited copies.
    pub fn embedded_files() -> impl Iterator<Item = (ScenarioId, &'static str)> {
        EMBEDDED.iter().map(|(s, f, _)| (*s, *f))
    }

    pub fn scenario(&self, id: ScenarioId) -> Result<&ScenarioData, DataError> {
        self.scenarios.get(&id).ok_or_else(|| DataError::MissingScenario(id.name().to_string()))
    }
}

fn parse_scenario_file(file: &str, text: &str) -> Result<ScenarioData, DataError> {
    toml::from_str::<ScenarioData>(text).map_err(|e| {
        let line = e.span().map_or(1, |s| text[..s.start.min(text.len())].matches('\n').count() + 1);
        let message = e.message().lines().next().unwrap_or("malformed TOML").to_string();
        DataError::Parse { file: file.to_string(), line, message }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn embedded_data_parses() {
        assert_eq!(Data::embedded().scenarios.len(), 7);
    }

    #[test]
    fn malformed_file_names_file_and_line() {
        let text = "[templates]\nok = [\"a\"]\nbroken = [\"b\"\n";
        let err = Data::parse(&[(ScenarioId::Laundry, "data/scenarios/laundry.toml".into(), text.into())]).unwrap_err();
        let msg = err.to_string();
        assert!(msg.starts_with("data/scenarios/laundry.toml:"), "{msg}");
        assert!(msg.contains(":3:") || msg.contains(":4:"), "{msg}");
    }

    #[test]
    fn unknown_key_is_an_error_with_line() {
        let text = "[templates]\nok = [\"a\"]\n\n[surfaces]\nx = 1\n";
        let err = Data::parse(&[(ScenarioId::Laundry, "f.toml".into(), text.into())]).unwrap_err();
        assert_eq!(err.to_string().split(':').nth(1), Some("4"), "{err}");
    }

    #[test]
    fn substitution() {
        assert_eq!(
            substitute("Serve {a} and {b}.", &[("a", "Smith".into()), ("b", "Clark".into())]).unwrap(),
            "Serve Smith and Clark."
        );
        assert_eq!(substitute("{x}", &[]), Err("x".to_string()));
    }
}
