//! The paper's prompts as templates: `data/prompts/*.toml`, embedded at build
//! time. Each file names its template, lists the variables it receives and
//! holds a `system` text and an optional `user` text with `{{variable}}`
//! placeholders. Loading checks that every placeholder is declared and every
//! declared variable is used; a malformed template is an error
//! `FILE:LINE: message`.

use std::collections::BTreeMap;

use serde::Deserialize;
use toml::Spanned;

use crate::error::{Error, Result};

/// The embedded prompt files, by template name.
pub const EMBEDDED: &[(&str, &str, &str)] = &[
    ("policy", "data/prompts/policy.toml", include_str!("../../../data/prompts/policy.toml")),
    (
        "coach_diagnosis",
        "data/prompts/coach_diagnosis.toml",
        include_str!("../../../data/prompts/coach_diagnosis.toml"),
    ),
    (
        "coach_correction",
        "data/prompts/coach_correction.toml",
        include_str!("../../../data/prompts/coach_correction.toml"),
    ),
    ("coach_repair", "data/prompts/coach_repair.toml", include_str!("../../../data/prompts/coach_repair.toml")),
    ("simuser", "data/prompts/simuser.toml", include_str!("../../../data/prompts/simuser.toml")),
];

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct File {
    name: String,
    variables: Vec<String>,
    system: Spanned<String>,
    #[serde(default)]
    user: Option<Spanned<String>>,
}

/// One parsed template.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Template {
    pub name: String,
    pub variables: Vec<String>,
    pub system: String,
    pub user: Option<String>,
}

/// A rendered template: the system message and the user message, if any.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Rendered {
    pub system: String,
    pub user: Option<String>,
}

fn line_of(text: &str, byte: usize) -> usize {
    text[..byte.min(text.len())].matches('\n').count() + 1
}

/// The `{{name}}` placeholders of `s`, each with its byte offset; an
/// unterminated `{{` is an error at its offset.
fn placeholders(s: &str) -> std::result::Result<Vec<(usize, String)>, (usize, String)> {
    let mut out = Vec::new();
    let mut rest = 0;
    while let Some(i) = s[rest..].find("{{") {
        let start = rest + i;
        let Some(j) = s[start + 2..].find("}}") else {
            return Err((start, "unterminated {{".into()));
        };
        let name = s[start + 2..start + 2 + j].trim();
        if name.is_empty() || !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
            // Quoted past its first line: an unclosed `{{` ran across lines
            // and broke the one-line error (found by the fuzzer).
            let shown = match name.split_once('\n') {
                Some((first, _)) => format!("{first}..."),
                None => name.to_string(),
            };
            return Err((start, format!("bad placeholder {{{{{shown}}}}}: names are letters, digits and _")));
        }
        out.push((start, name.to_string()));
        rest = start + 2 + j + 2;
    }
    Ok(out)
}

impl Template {
    /// Parses a template file; errors are `FILE:LINE: message`.
    pub fn parse(file: &str, text: &str) -> Result<Template> {
        let at = |line: usize, msg: String| Error::Usage(format!("{file}:{line}: {msg}"));
        let f: File = toml::from_str(text).map_err(|e| {
            let line = e.span().map_or(1, |s| line_of(text, s.start));
            at(line, e.message().lines().next().unwrap_or("malformed TOML").to_string())
        })?;
        let mut used = std::collections::BTreeSet::new();
        for field in std::iter::once(&f.system).chain(f.user.as_ref()) {
            let raw = &text[field.span()];
            // A multi-line string drops the newline right after its opening quotes.
            let skip = usize::from(raw.starts_with("\"\"\"\n") || raw.starts_with("'''\n"));
            let first = line_of(text, field.span().start) + skip;
            let value = field.get_ref();
            let found = placeholders(value).map_err(|(i, m)| at(first + line_of(value, i) - 1, m))?;
            for (i, name) in found {
                if !f.variables.contains(&name) {
                    return Err(at(
                        first + line_of(value, i) - 1,
                        format!("{{{{{name}}}}} is not declared in `variables` ({})", f.variables.join(", ")),
                    ));
                }
                used.insert(name);
            }
        }
        if let Some(v) = f.variables.iter().find(|v| !used.contains(*v)) {
            let line = text.find("variables").map_or(1, |i| line_of(text, i));
            return Err(at(line, format!("variable {v:?} is declared but the template never uses it")));
        }
        Ok(Template {
            name: f.name,
            variables: f.variables,
            system: f.system.into_inner(),
            user: f.user.map(Spanned::into_inner),
        })
    }

    /// Fills every placeholder. A variable the template declares but `vars`
    /// lacks is a bug in the caller.
    pub fn render(&self, vars: &BTreeMap<&str, String>) -> Rendered {
        for v in &self.variables {
            assert!(vars.contains_key(v.as_str()), "template {}: no value for {v}", self.name);
        }
        let fill = |s: &str| {
            let mut out = String::with_capacity(s.len());
            let mut rest = s;
            while let Some(i) = rest.find("{{") {
                out.push_str(&rest[..i]);
                let j = rest[i..].find("}}").expect("validated") + i;
                out.push_str(&vars[rest[i + 2..j].trim()]);
                rest = &rest[j + 2..];
            }
            out.push_str(rest);
            out
        };
        Rendered { system: fill(&self.system), user: self.user.as_deref().map(fill) }
    }
}

/// Every embedded template, by name.
#[derive(Clone, Debug)]
pub struct Prompts {
    pub templates: BTreeMap<String, Template>,
}

impl Prompts {
    /// Parses `(name, file, text)` triples; the file's `name` must match.
    pub fn parse(files: &[(&str, &str, &str)]) -> Result<Prompts> {
        let mut templates = BTreeMap::new();
        for (name, file, text) in files {
            let t = Template::parse(file, text)?;
            if t.name != *name {
                return Err(Error::Usage(format!("{file}:1: template is named {:?}, expected {name:?}", t.name)));
            }
            templates.insert(name.to_string(), t);
        }
        Ok(Prompts { templates })
    }

    /// The embedded templates (checked by a test, so this cannot fail).
    pub fn embedded() -> &'static Prompts {
        static P: std::sync::OnceLock<Prompts> = std::sync::OnceLock::new();
        P.get_or_init(|| Prompts::parse(EMBEDDED).expect("embedded prompts parse"))
    }

    pub fn get(&self, name: &str) -> &Template {
        self.templates.get(name).unwrap_or_else(|| panic!("no prompt template {name}"))
    }
}

#[cfg(test)]
mod tests {
    use magma_schemas::ToolSpec;
    use magma_schemas::chat::system_message;

    use super::*;

    /// `check(text, expected)`: a template file parses, or fails with exactly
    /// `expected`.
    fn check(text: &str, expected: &str) {
        let got = match Template::parse("t.toml", text) {
            Ok(t) => format!("ok {}", t.name),
            Err(e) => e.to_string(),
        };
        assert_eq!(got, expected, "{text}");
    }

    #[test]
    fn embedded_templates_parse() {
        let p = Prompts::embedded();
        assert_eq!(p.templates.len(), EMBEDDED.len());
    }

    #[test]
    fn malformed_templates_name_file_and_line() {
        check("name = \"a\"\nvariables = [\"x\"]\nsystem = \"\"\"\nhello\n{{x}}\"\"\"\n", "ok a");
        check(
            "name = \"a\"\nvariables = [\"x\"]\nsystem = \"\"\"\nhello\n{{y}}\"\"\"\n",
            "t.toml:5: {{y}} is not declared in `variables` (x)",
        );
        check("name = \"a\"\nvariables = [\"x\"]\nsystem = \"hi {{x\"\n", "t.toml:3: unterminated {{");
        check(
            "name = \"a\"\nvariables = [\"x\", \"z\"]\nsystem = \"{{x}}\"\nuser = \"\"\"\n\n{{ x }}\"\"\"\n",
            "t.toml:2: variable \"z\" is declared but the template never uses it",
        );
        check(
            "name = \"a\"\nvariables = []\nsystem = \"x\"\nuser = \"{{a b}}\"\n",
            "t.toml:4: bad placeholder {{a b}}: names are letters, digits and _",
        );
        check("name = \"a\"\nvariables = []\nsystem = 3\n", "t.toml:3: invalid type: integer `3`, expected a string");
        check("name = \"a\"\nvariables = []\n", "t.toml:1: missing field `system`");
    }

    #[test]
    fn policy_prompt_renders_the_logged_system_message() {
        let tools = vec![ToolSpec::new(
            "take",
            "Take an object.",
            vec![magma_schemas::ParamSpec::required("name", magma_schemas::ParamType::Str, "what")],
        )];
        let schemas: Vec<serde_json::Value> = tools.iter().map(ToolSpec::json_schema).collect();
        let vars = BTreeMap::from([("tools", serde_json::to_string(&schemas).unwrap())]);
        let r = Prompts::embedded().get("policy").render(&vars);
        assert_eq!(r.system, system_message(&tools).content);
        assert_eq!(r.user, None);
    }
}
