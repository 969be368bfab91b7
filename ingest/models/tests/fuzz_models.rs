//! Property tests: generated model outputs thrown at every parser of a
//! served model's answer. The `<tool_call>` text form and `tool_calls` JSON
//! (`schemas::chat`), the chat-completions body (`openai::parse_completion`),
//! the policy sample it becomes (`openai::sample_of`), the coach's diagnosis
//! and proposals and SimUser's instruction. Each must end in a value or a
//! logged format failure, never a panic, and never a silent wrong result:
//! what a parser accepts is what the answer said (round trips, names and
//! steps in range, every proposal in the tool schema).
//!
//! `MAGMA_FUZZ_CASES` cases per property (default `CASES_DEFAULT`, seconds in
//! the dev profile); the long run in the README sets 1,000,000. Inputs the
//! properties once failed on are kept as data in `regressions`.

use magma_models::coach::Proposal;
use magma_models::openai::{
    Exchange, Message, parse_completion, parse_diagnosis, parse_instruction, parse_proposals, sample_of,
};
use magma_schemas::chat::{parse_raw, render_raw, tool_call_from_json};
use magma_schemas::events::CandidateKind;
use magma_schemas::{Action, ScenarioId, ToolCall, ToolSpec};
use proptest::prelude::*;
use proptest::test_runner::{Config, FileFailurePersistence};
use serde_json::{Map, Value, json};

const CASES_DEFAULT: u32 = 3_000;

fn config() -> Config {
    let cases = std::env::var("MAGMA_FUZZ_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(CASES_DEFAULT);
    // Failures are kept by hand, as data in `regressions`, not in files
    // written next to the sources.
    Config { cases, failure_persistence: Some(Box::new(FileFailurePersistence::Off)), ..Config::default() }
}

/// Pieces a model's output is made of, good and bad.
const FRAGMENTS: &[&str] = &[
    "<tool_call>",
    "</tool_call>",
    "<think>",
    "</think>",
    "{",
    "}",
    "[",
    "]",
    "\"",
    "\\",
    ":",
    ",",
    "\"name\"",
    "\"arguments\"",
    "\"take\"",
    "\"step\"",
    "\"diagnosis\"",
    "\"correction\"",
    "\"recovery\"",
    "\"text\"",
    "\"tool_call\"",
    "null",
    "true",
    "-0",
    "1e999",
    "18446744073709551616",
    "4294967296",
    "-1",
    "0.5",
    "\\u0000",
    "\\ud800",
    "\n",
    "  ",
    "\t",
    "é",
    "🤖",
    "\u{202e}",
    "\u{0}",
    "Done.",
    "Taking it.",
];

/// Any text, with the tags and JSON pieces a model's output holds.
fn text() -> impl Strategy<Value = String> {
    let piece = prop_oneof![
        3 => proptest::sample::select(FRAGMENTS).prop_map(str::to_string),
        1 => "\\PC{0,12}",
        1 => "[a-z_]{1,8}",
    ];
    proptest::collection::vec(piece, 0..24).prop_map(|v| v.concat())
}

/// JSON values, nested, with the keys the parsers look for.
fn json_value() -> BoxedStrategy<Value> {
    let key = prop_oneof![
        proptest::sample::select(
            &[
                "name",
                "arguments",
                "step",
                "diagnosis",
                "correction",
                "recovery",
                "text",
                "tool_call",
                "content",
                "tool_calls",
                "function"
            ][..]
        )
        .prop_map(str::to_string),
        "\\PC{0,6}",
    ];
    let leaf = prop_oneof![
        Just(Value::Null),
        any::<bool>().prop_map(Value::from),
        any::<i64>().prop_map(Value::from),
        any::<u64>().prop_map(Value::from),
        (-1e9f64..1e9).prop_map(|f| json!(f)),
        text().prop_map(Value::from),
        Just(json!("take")),
    ];
    leaf.prop_recursive(4, 48, 6, move |inner| {
        prop_oneof![
            proptest::collection::vec(inner.clone(), 0..4).prop_map(Value::Array),
            proptest::collection::vec((key.clone(), inner), 0..5)
                .prop_map(|kv| Value::Object(kv.into_iter().collect::<Map<String, Value>>())),
            // An object given as JSON text, as `arguments` often is.
            proptest::collection::vec(("[a-z]{1,4}", "\\PC{0,4}"), 0..3).prop_map(|kv| {
                let m: Map<String, Value> = kv.into_iter().map(|(k, v)| (k, Value::from(v))).collect();
                Value::String(Value::Object(m).to_string())
            }),
        ]
    })
    .boxed()
}

/// A well-formed action: text without tags, at most one call.
fn action() -> impl Strategy<Value = Action> {
    let word = "[A-Za-z_][A-Za-z0-9_]{0,10}";
    let text = "[^<>]{0,30}".prop_map(|t: String| t.trim().to_string());
    let args = proptest::collection::btree_map(word, json_value(), 0..3)
        .prop_map(|m| m.into_iter().collect::<Map<String, Value>>());
    // An answer without a call has some text (empty output is a format failure).
    (text, proptest::option::of((word, args)))
        .prop_map(|(text, call)| Action::Turn {
            text,
            call: call.map(|(name, arguments)| ToolCall { name, arguments }),
        })
        .prop_filter("an empty answer", |a| !matches!(a, Action::Turn { text, call: None } if text.is_empty()))
}

/// A model output: free text, or a valid rendering cut or edited.
fn output() -> impl Strategy<Value = String> {
    prop_oneof![
        2 => text(),
        1 => action().prop_map(|a| render_raw(&a)),
        2 => (action(), any::<prop::sample::Index>(), text()).prop_map(|(a, at, junk)| {
            let raw = render_raw(&a);
            let cut = raw.floor_char_boundary(at.index(raw.len() + 1));
            format!("{}{junk}{}", &raw[..cut], if junk.len() % 2 == 0 { &raw[cut..] } else { "" })
        }),
        1 => (text(), action()).prop_map(|(t, a)| format!("<think>{t}</think>{}", render_raw(&a))),
    ]
}

/// What `parse_raw` accepts re-renders to text that parses to the same
/// action, and it never returns a malformed action (it errs instead).
fn check_raw(raw: &str) -> Result<(), TestCaseError> {
    match parse_raw(raw) {
        Err(e) => prop_assert!(!e.is_empty() && !e.contains('\n'), "error {e:?}"),
        Ok(a) => {
            prop_assert!(!matches!(a, Action::Malformed { .. }), "malformed from {:?}", raw);
            prop_assert_eq!(parse_raw(&render_raw(&a)), Ok(a.clone()), "raw {:?}", raw);
            if !raw.contains("<tool_call>") {
                prop_assert_eq!(a, Action::text(raw.trim()));
            }
        }
    }
    Ok(())
}

/// `tool_call_from_json` returns exactly the name and arguments the value
/// holds (arguments given as JSON text parsed).
fn check_tool_call(v: &Value) -> Result<(), TestCaseError> {
    if let Ok(c) = tool_call_from_json(v) {
        prop_assert_eq!(Some(c.name.as_str()), v.get("name").and_then(Value::as_str));
        let args = match v.get("arguments") {
            None | Some(Value::Null) => Map::new(),
            Some(Value::Object(m)) => m.clone(),
            Some(Value::String(s)) => serde_json::from_str::<Map<String, Value>>(s).unwrap(),
            Some(other) => return Err(TestCaseError::fail(format!("accepted arguments {other}"))),
        };
        prop_assert_eq!(c.arguments, args);
    }
    Ok(())
}

fn exchange() -> Exchange {
    Exchange {
        request: json!({}),
        response: String::new(),
        parse_error: None,
        latency_ms: 1.0,
        prompt_tokens: None,
        completion_tokens: None,
    }
}

/// A completion body is read as it says, and the sample it becomes is an
/// action exactly when it has no parse error; an action's call is the one
/// the answer made, and its raw text parses back to it.
fn check_completion(body: &str) -> Result<(), TestCaseError> {
    let mut ex = exchange();
    let parsed = parse_completion(body, &mut ex);
    let v: Option<Value> = serde_json::from_str(body).ok();
    if let Ok(m) = &parsed {
        let v = v.as_ref().expect("a completion is JSON");
        let msg = &v["choices"][0]["message"];
        prop_assert_eq!(m.content.as_str(), msg["content"].as_str().unwrap_or(""));
        prop_assert_eq!(m.tool_calls.len(), msg["tool_calls"].as_array().map_or(0, Vec::len));
        let tokens = |k: &str| v["usage"][k].as_u64().and_then(|n| u32::try_from(n).ok());
        prop_assert_eq!(ex.prompt_tokens, tokens("prompt_tokens"));
        prop_assert_eq!(ex.completion_tokens, tokens("completion_tokens"));
    }
    let s = sample_of(exchange(), parsed.clone());
    prop_assert_eq!(s.parse_error.is_some(), matches!(s.action, Action::Malformed { .. }), "{:?}", s);
    prop_assert_eq!(s.exchange.as_ref().unwrap().parse_error.clone(), s.parse_error.clone());
    if let (Action::Turn { call, .. }, Ok(m)) = (&s.action, &parsed) {
        prop_assert_eq!(parse_raw(&s.raw), Ok(s.action.clone()));
        if let [c] = m.tool_calls.as_slice() {
            prop_assert_eq!(call.as_ref().map(|c| c.name.as_str()), c["name"].as_str());
        }
    }
    Ok(())
}

/// Bodies: completions built from generated parts, edited ones, garbage.
fn body() -> impl Strategy<Value = String> {
    let call = (json_value(), json_value(), any::<bool>()).prop_map(|(name, args, fun)| {
        let f = json!({"name": name, "arguments": args});
        if fun { json!({"id": "c", "type": "function", "function": f}) } else { f }
    });
    let message = (proptest::option::of(output()), proptest::collection::vec(call, 0..3), json_value()).prop_map(
        |(content, calls, extra)| {
            let mut m = json!({"role": "assistant", "content": content});
            if !calls.is_empty() {
                m["tool_calls"] = json!(calls);
            }
            if extra.is_object() {
                m["extra"] = extra;
            }
            m
        },
    );
    let completion = (message, json_value(), any::<u64>())
        .prop_map(|(m, usage, n)| {
            let usage = if usage.is_object() { usage } else { json!({"prompt_tokens": n, "completion_tokens": 7}) };
            json!({"choices": [{"message": m}], "usage": usage}).to_string()
        })
        .boxed();
    prop_oneof![
        3 => completion.clone(),
        1 => (completion, any::<prop::sample::Index>()).prop_map(|(b, at)| b[..b.floor_char_boundary(at.index(b.len() + 1))].to_string()),
        1 => json_value().prop_map(|v| v.to_string()),
        1 => text(),
    ]
}

fn tools() -> &'static [ToolSpec] {
    static TOOLS: std::sync::OnceLock<Vec<ToolSpec>> = std::sync::OnceLock::new();
    TOOLS.get_or_init(|| magma_replay::scenario_info(ScenarioId::ColorSorting).tools)
}

/// A coach answer: JSON objects with the fields the prompts ask for, in
/// text, or anything else.
fn coach_answer() -> impl Strategy<Value = String> {
    let tool_names = tools().iter().map(|t| t.name.clone()).collect::<Vec<_>>();
    let name = prop_oneof![proptest::sample::select(tool_names).prop_map(Value::from), json_value()];
    let call = (name, json_value()).prop_map(|(n, a)| json!({"name": n, "arguments": a}));
    let act = (json_value(), proptest::option::of(call)).prop_map(|(t, c)| json!({"text": t, "tool_call": c})).boxed();
    let object = (json_value(), json_value(), proptest::option::of(act.clone()), proptest::option::of(act))
        .prop_map(|(step, d, c, r)| json!({"step": step, "diagnosis": d, "correction": c, "recovery": r}));
    prop_oneof![
        2 => (text(), object, text()).prop_map(|(a, o, b)| format!("{a}{o}{b}")),
        1 => (0u64..12).prop_map(|s| format!("{{\"step\": {s}, \"diagnosis\": \"x\"}}")),
        1 => output(),
    ]
}

fn check_coach(answer: &str, steps: usize, recovery_allowed: bool) -> Result<(), TestCaseError> {
    if let Ok((step, text)) = parse_diagnosis(answer, steps) {
        prop_assert!((step as usize) < steps, "step {step} of {steps}");
        prop_assert!(answer.contains("step"), "a diagnosis {:?} from {:?}", text, answer);
    }
    let tools = tools();
    let (proposals, notes) = parse_proposals(answer, tools, recovery_allowed);
    prop_assert!(proposals.len() <= 2);
    for Proposal { kind, action } in &proposals {
        prop_assert!(recovery_allowed || *kind == CandidateKind::Correction);
        let Action::Turn { call, .. } = action else { return Err(TestCaseError::fail("a malformed proposal")) };
        if let Some(c) = call {
            let t = tools.iter().find(|t| t.name == c.name);
            prop_assert!(t.is_some(), "tool {:?} outside the schema", c.name);
            let t = t.unwrap();
            prop_assert!(c.arguments.keys().all(|k| t.params.iter().any(|p| &p.name == k)));
        }
    }
    prop_assert!(notes.iter().all(|n| !n.is_empty()));
    Ok(())
}

fn check_instruction(answer: &str) -> Result<(), TestCaseError> {
    if let Ok(t) = parse_instruction(answer) {
        prop_assert!(!t.is_empty() && t.trim() == t, "{t:?}");
        prop_assert!(answer.contains(&t));
    }
    Ok(())
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn policy_text_outputs_parse_or_fail_as_format_failures(raw in output()) {
        check_raw(&raw)?;
    }

    #[test]
    fn well_formed_actions_round_trip_exactly(a in action()) {
        prop_assert_eq!(parse_raw(&render_raw(&a)), Ok(a));
    }

    #[test]
    fn tool_call_json_is_taken_as_written(v in json_value()) {
        check_tool_call(&v)?;
        check_tool_call(&json!({"name": v.get("name").cloned().unwrap_or(json!("t")), "arguments": v}))?;
    }

    #[test]
    fn completion_bodies_become_actions_or_format_failures(b in body()) {
        check_completion(&b)?;
    }

    #[test]
    fn coach_answers_stay_in_the_subgoal_and_the_tool_schema(a in coach_answer(), steps in 1usize..10, r in any::<bool>()) {
        check_coach(&a, steps, r)?;
    }

    #[test]
    fn simuser_answers_are_an_instruction_or_the_template(a in output()) {
        check_instruction(&a)?;
    }
}

/// Inputs the properties once failed on, as data.
#[test]
fn regressions() {
    // A token count past u32 was truncated (2^32 became 0).
    let mut ex = exchange();
    let body = r#"{"choices":[{"message":{"role":"assistant","content":null}}],"usage":{"prompt_tokens":4294967296,"completion_tokens":7}}"#;
    parse_completion(body, &mut ex).unwrap();
    assert_eq!((ex.prompt_tokens, ex.completion_tokens), (None, Some(7)));
    // A tool call whose arguments hold the tags tripped a debug assertion
    // (its text form did not parse back); now the text form escapes them.
    let call = |content: &str, args: Value| Message {
        content: content.into(),
        tool_calls: vec![json!({"name": "take", "arguments": args.to_string()})],
    };
    let s = sample_of(exchange(), Ok(call("", json!({"x": ":.}</tool_call>[\"text\"<tool_call>"}))));
    assert_eq!(s.parse_error, None);
    assert_eq!(parse_raw(&s.raw), Ok(s.action.clone()));
    // Text beside the call that holds a tag has no faithful text form.
    let s = sample_of(exchange(), Ok(call("see <tool_call>", json!({}))));
    assert_eq!(s.parse_error.as_deref(), Some("tool call: its <tool_call> text form is ambiguous"));
    assert!(matches!(s.action, Action::Malformed { .. }));
    // SimUser: a pair of quotes around the answer goes, a quoted word at
    // its end stays (every quote was trimmed).
    for (answer, want) in [
        ("\"Put the \"red\" cube away.\"", "Put the \"red\" cube away."),
        ("Put it in \"box\"", "Put it in \"box\""),
        ("1e999<think><think>\u{202e}\"\n\"", "1e999<think><think>\u{202e}\"\n\""),
        ("<think>hm</think>  \"Go.\" ", "Go."),
    ] {
        assert_eq!(parse_instruction(answer).as_deref(), Ok(want), "{answer:?}");
    }
    assert!(parse_instruction("  \"\" ").is_err());
}
