//! Tool specifications (the interface `U` the policy sees) and their rendering
//! as OpenAI-style JSON schemas.

use serde::{Deserialize, Serialize};
use serde_json::{Map, Value, json};

/// Argument types of the paper's tool signatures.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ParamType {
    /// `str`
    Str,
    /// `int`
    Int,
    /// `List[str]`
    ListStr,
    /// `Dict` of object name to area name (`Dict[str, str]`)
    DictStr,
}

impl ParamType {
    pub fn python(self) -> &'static str {
        match self {
            ParamType::Str => "str",
            ParamType::Int => "int",
            ParamType::ListStr => "List[str]",
            ParamType::DictStr => "Dict",
        }
    }

    /// Whether a JSON value has this type.
    pub fn accepts(self, v: &Value) -> bool {
        match self {
            ParamType::Str => v.is_string(),
            ParamType::Int => v.as_i64().is_some(),
            ParamType::ListStr => v.as_array().is_some_and(|a| a.iter().all(Value::is_string)),
            ParamType::DictStr => v.as_object().is_some_and(|o| o.values().all(Value::is_string)),
        }
    }

    fn json_schema(self) -> Value {
        match self {
            ParamType::Str => json!({"type": "string"}),
            ParamType::Int => json!({"type": "integer"}),
            ParamType::ListStr => json!({"type": "array", "items": {"type": "string"}}),
            ParamType::DictStr => {
                json!({"type": "object", "additionalProperties": {"type": "string"}})
            }
        }
    }
}

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ParamSpec {
    pub name: String,
    #[serde(rename = "type")]
    pub ty: ParamType,
    pub required: bool,
    pub description: String,
}

#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ToolSpec {
    pub name: String,
    pub description: String,
    pub params: Vec<ParamSpec>,
}

impl ParamSpec {
    /// A required argument.
    pub fn required(name: &str, ty: ParamType, description: &str) -> ParamSpec {
        ParamSpec { name: name.into(), ty, required: true, description: description.into() }
    }

    /// An optional argument (`Optional[...]`).
    pub fn optional(name: &str, ty: ParamType, description: &str) -> ParamSpec {
        ParamSpec { name: name.into(), ty, required: false, description: description.into() }
    }
}

impl ToolSpec {
    pub fn new(name: &str, description: &str, params: Vec<ParamSpec>) -> ToolSpec {
        ToolSpec { name: name.into(), description: description.into(), params }
    }

    /// The Python-like signature the paper prints, e.g. `take(name : str)`.
    pub fn signature(&self) -> String {
        let params: Vec<String> = self
            .params
            .iter()
            .map(|p| {
                if p.required {
                    format!("{} : {}", p.name, p.ty.python())
                } else {
                    format!("{} : Optional[{}]", p.name, p.ty.python())
                }
            })
            .collect();
        format!("{}({})", self.name, params.join(", "))
    }

    /// The tool as an OpenAI chat-completions `tools` entry.
    pub fn json_schema(&self) -> Value {
        let mut props = Map::new();
        let mut required = Vec::new();
        for p in &self.params {
            let mut s = p.ty.json_schema();
            s["description"] = Value::String(p.description.clone());
            props.insert(p.name.clone(), s);
            if p.required {
                required.push(Value::String(p.name.clone()));
            }
        }
        json!({
            "type": "function",
            "function": {
                "name": self.name,
                "description": self.description,
                "parameters": {
                    "type": "object",
                    "properties": Value::Object(props),
                    "required": required,
                    "additionalProperties": false,
                }
            }
        })
    }
}
