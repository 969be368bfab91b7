//! Real-model plumbing against a scripted OpenAI-compatible server the test
//! starts on loopback (`magma_models::openai_stub`): retries on transport
//! errors, timeouts, 429 and 5xx but not on 400; tool-call, text
//! `<tool_call>` and garbage replies; the policy, coach and SimUser through
//! `magma gen`, with every request accounted for in the log, the API key
//! nowhere in the lake, https against a CA the test makes, replay without
//! the server, and `--concurrency` leaving the lake's structure (or, for a
//! deterministic policy, its bytes) unchanged; adaptive limits: a server
//! that serves one request at a time never gets a copy of what it serves,
//! a hanging server in a pool of two costs no answer, and `--resume` after
//! a SIGKILL against a pool gives the uninterrupted lake. An opt-in smoke test (`MAGMA_SMOKE_LLM=1`) runs a real small
//! model served by llama.cpp's server.

use std::collections::BTreeMap;
use std::path::Path;
use std::process::Command;
use std::time::Duration;

use magma_models::openai::{Client, Endpoint, Settings, sample_of};
use magma_models::openai_stub::{Reply, Stub, completion};
use magma_schemas::events::{Event, Role};
use magma_schemas::{Action, FailureClass};
use magma_tests::{Run, digests, run_events};
use serde_json::{Value, json};

const BIN: &str = env!("CARGO_BIN_EXE_magma");
const KEY: &str = "sk-test-4f9c2e7d1b";

fn scratch(name: &str) -> std::path::PathBuf {
    magma_tests::scratch("openai", name)
}

/// Fast settings: short timeout, short backoff.
fn settings(retries: u32) -> Settings {
    Settings { timeout: Duration::from_millis(400), retries, backoff_ms: 5, ..Settings::default() }
}

fn client(stub: &Stub, retries: u32) -> Client {
    let ep = Endpoint::parse(&format!("openai:{}#stub-model", stub.base_url())).unwrap();
    Client::with_key(ep, settings(retries), Some(KEY.into())).unwrap()
}

fn ok_text(t: &str) -> Reply {
    Reply::Text(t.into())
}

/// `check(script, requests, outcome)`: the replies the stub gives in turn,
/// how many requests the client made, and `ok:<content>` or the error.
fn check(script: Vec<Reply>, retries: u32, requests: usize, outcome: &str) {
    let script2 = script.clone();
    let stub = Stub::start(move |i, _| script2.get(i).cloned().unwrap_or(Reply::Status(599, "script over".into())));
    let (ex, result) = client(&stub, retries).chat(json!({"model": "stub-model", "messages": []}));
    let got = match &result {
        Ok(m) => format!("ok:{}", m.content),
        Err(e) => e.clone(),
    };
    assert_eq!(stub.received().len(), requests, "requests for {script:?}");
    assert_eq!(ex.request["attempts"].as_array().unwrap().len(), requests);
    assert!(got.starts_with(outcome), "{got:?} does not start with {outcome:?}");
    assert_eq!(ex.parse_error.is_some(), result.is_err());
    for r in stub.received() {
        assert_eq!(r.authorization.as_deref(), Some(format!("Bearer {KEY}").as_str()));
    }
    assert!(!serde_json::to_string(&ex.request).unwrap().contains(KEY));
}

#[test]
fn retries_on_5xx_429_and_timeouts_but_not_on_4xx() {
    check(vec![ok_text("hi")], 3, 1, "ok:hi");
    check(vec![Reply::Status(500, "boom".into()), Reply::Status(503, "".into()), ok_text("hi")], 3, 3, "ok:hi");
    check(vec![Reply::TooMany(0), ok_text("hi")], 3, 2, "ok:hi");
    check(vec![Reply::Status(400, "{\"error\":\"bad\"}".into()), ok_text("hi")], 3, 1, "http status 400");
    check(vec![Reply::Status(404, "no".into())], 3, 1, "http status 404");
    // Bounded: 1 + retries attempts, then the last error.
    check(vec![Reply::Status(500, "a".into()); 5], 2, 3, "http status 500: a (after 3 attempt(s))");
    // A slow reply times out and is retried.
    check(vec![Reply::Delay(Duration::from_millis(1500), Box::new(ok_text("late"))), ok_text("hi")], 2, 2, "ok:hi");
    // A 200 that is not a completion is final: no retry, the body kept whole.
    check(vec![Reply::Raw("<html>garbage".into())], 3, 1, "response is not JSON");
    check(vec![Reply::Raw("{\"choices\": []}".into())], 3, 1, "response has no choices[0].message");
}

#[test]
fn a_timeout_is_a_transport_error_and_the_body_is_logged_whole() {
    let stub = Stub::start(|_, _| Reply::Delay(Duration::from_millis(1500), Box::new(Reply::Text("late".into()))));
    let (ex, result) = client(&stub, 1).chat(json!({}));
    let e = result.unwrap_err();
    assert!(e.starts_with("transport: "), "{e}");
    assert!(e.to_lowercase().contains("timeout") || e.to_lowercase().contains("timed out"), "{e}");
    assert!(ex.latency_ms >= 800.0, "two attempts of 400 ms: {}", ex.latency_ms);
    let garbage = "{\"choices\": [{\"message\": {\"content\": 7}}]} trailing";
    let stub = Stub::start(move |_, _| Reply::Raw(garbage.into()));
    let (ex, _) = client(&stub, 0).chat(json!({}));
    assert_eq!(ex.response, garbage);
}

/// `sample(reply)`: the action a policy reply becomes and its parse error.
fn sample(reply: Reply) -> (Action, Option<String>) {
    let stub = Stub::start(move |_, _| reply.clone());
    let (ex, result) = client(&stub, 0).chat(json!({}));
    let s = sample_of(ex, result);
    assert_eq!(s.exchange.as_ref().unwrap().prompt_tokens, s.prompt_tokens);
    (s.action, s.parse_error)
}

#[test]
fn tool_call_text_and_garbage_replies_become_actions_or_format_failures() {
    let call = Action::call("Taking it.", "take", json!({"name": "cube_red"}));
    let tc =
        Reply::ToolCall { content: "Taking it.".into(), name: "take".into(), arguments: json!({"name": "cube_red"}) };
    assert_eq!(sample(tc), (call.clone(), None));
    let text = "<think>the red one</think>Taking it.\n<tool_call>\n{\"name\": \"take\", \"arguments\": {\"name\": \"cube_red\"}}\n</tool_call>";
    assert_eq!(sample(Reply::Text(text.into())), (call, None));
    assert_eq!(sample(Reply::Text("All done.".into())), (Action::text("All done."), None));
    let (a, e) = sample(Reply::Text("<tool_call>{\"name\": ".into()));
    assert!(matches!(a, Action::Malformed { .. }) && e.unwrap().contains("unterminated"));
    let two = completion(json!({"role": "assistant", "content": "", "tool_calls": [
        {"id": "a", "type": "function", "function": {"name": "x", "arguments": "{}"}},
        {"id": "b", "type": "function", "function": {"name": "y", "arguments": "{}"}}]}));
    let (a, e) = sample(Reply::Raw(two));
    assert!(matches!(a, Action::Malformed { .. }));
    assert_eq!(e.unwrap(), "2 tool calls; at most one is allowed");
    let (a, e) = sample(Reply::Status(400, "bad request".into()));
    assert_eq!(a, Action::Malformed { raw: String::new() });
    assert!(e.unwrap().starts_with("http status 400: bad request"));
}

/// Runs the binary with the stub's settings in the environment.
fn magma(args: &[&str]) -> Run {
    magma_env(args, &[])
}

fn magma_env(args: &[&str], env: &[(&str, &str)]) -> Run {
    // The test's own settings go last, so they win.
    let out = Command::new(BIN)
        .args(args)
        .env("MAGMA_API_KEY", KEY)
        .env("MAGMA_OPENAI_TIMEOUT_S", "0.5")
        .env("MAGMA_OPENAI_RETRIES", "2")
        .env("MAGMA_OPENAI_BACKOFF_MS", "5")
        .envs(env.iter().copied())
        .stdin(std::process::Stdio::null())
        .output()
        .unwrap();
    Run {
        code: out.status.code().unwrap_or(-1),
        stdout: String::from_utf8_lossy(&out.stdout).into_owned(),
        stderr: String::from_utf8_lossy(&out.stderr).into_owned(),
    }
}

/// The first tool of a policy request, called with its required arguments
/// filled by the first entity-looking string of the prompt (or "x").
fn first_tool_call(body: &Value) -> (String, Value) {
    let tool = &body["tools"][0]["function"];
    let mut args = serde_json::Map::new();
    for r in tool["parameters"]["required"].as_array().into_iter().flatten() {
        let ty = &tool["parameters"]["properties"][r.as_str().unwrap()]["type"];
        let v = match ty.as_str() {
            Some("integer") => json!(1),
            Some("array") => json!(["x"]),
            Some("object") => json!({"x": "y"}),
            _ => json!("x"),
        };
        args.insert(r.as_str().unwrap().into(), v);
    }
    (tool["name"].as_str().unwrap().to_string(), Value::Object(args))
}

fn system_text(body: &Value) -> String {
    body["messages"][0]["content"].as_str().unwrap_or("").to_string()
}

/// A deterministic mixed script, keyed by a hash of the request itself (so
/// the same request gets the same reply whatever order requests arrive
/// in): a 500 or a 429 before the answer, a 400 (final), or an answer that
/// is a tool call, a text `<tool_call>`, a text reply or garbage.
fn mixed(body: &Value, seen: &std::sync::Mutex<BTreeMap<String, u32>>) -> Reply {
    let key = body.to_string();
    let h = key.bytes().fold(7u64, |a, b| a.wrapping_mul(31).wrapping_add(b as u64));
    let tries = {
        let mut m = seen.lock().unwrap();
        let n = m.entry(key).or_insert(0);
        *n += 1;
        *n
    };
    if tries == 1 && h % 6 == 0 {
        return Reply::Status(500, "overloaded".into());
    }
    if tries == 1 && h % 6 == 1 {
        return Reply::TooMany(0);
    }
    if h % 6 == 2 {
        return Reply::Status(400, "context too long".into());
    }
    let (name, arguments) = first_tool_call(body);
    match (h / 6) % 4 {
        0 => Reply::ToolCall { content: String::new(), name, arguments },
        1 => Reply::Text(format!("<tool_call>{}</tool_call>", json!({"name": name, "arguments": arguments}))),
        2 => Reply::Text("Done.".into()),
        _ => Reply::Text("<tool_call>{garbage".into()),
    }
}

fn policy_calls(events: &[Event]) -> Vec<&magma_schemas::events::ModelCall> {
    events
        .iter()
        .filter_map(|e| match e {
            Event::ModelCall(m) if m.role == Role::Policy => Some(m),
            _ => None,
        })
        .collect()
}

fn no_file_contains(dir: &Path, needle: &str) {
    for (rel, _) in digests(dir) {
        let bytes = std::fs::read(dir.join(&rel)).unwrap();
        assert!(!bytes.windows(needle.len()).any(|w| w == needle.as_bytes()), "{rel} contains the API key");
    }
}

/// Run `p` of a fresh lake `name`: the rollout collector over 21 tasks with
/// a policy served by a stub answering `mixed`. The stub (still up), the
/// lake and the policy spec.
fn served_rollout_run(name: &str) -> (Stub, std::path::PathBuf, String) {
    let seen = std::sync::Mutex::new(BTreeMap::new());
    let stub = Stub::start(move |_, body| mixed(body, &seen));
    let lake = scratch(name);
    let spec = format!("openai:{}#stub-model", stub.base_url());
    let l = lake.to_str().unwrap();
    let r = magma(&["gen", "--lake", l, "--run", "p", "--collector", "rollout", "--tasks", "21", "--policy", &spec]);
    assert_eq!(r.code, 0, "{r:?}");
    (stub, lake, spec)
}

#[test]
fn gen_with_a_served_policy_logs_every_request_and_never_the_key() {
    let (stub, lake, spec) = served_rollout_run("policy");
    let l = lake.to_str().unwrap();
    let events = run_events(&lake, "p");
    let calls = policy_calls(&events);
    assert!(calls.len() >= 7, "{} calls", calls.len());
    // Nothing lost: every request the server saw is an attempt of a logged call.
    let attempts: usize = calls.iter().map(|c| c.request["attempts"].as_array().unwrap().len()).sum();
    assert_eq!(attempts, stub.received().len());
    let mut classes = BTreeMap::new();
    let by_call: BTreeMap<u64, &magma_schemas::events::Transition> = events
        .iter()
        .filter_map(|e| match e {
            Event::Transition(t) => t.model_call.map(|c| (c, t)),
            _ => None,
        })
        .collect();
    for c in &calls {
        assert_eq!(c.model, spec);
        assert!(c.latency_ms > 0.0);
        assert_eq!(c.request["body"]["model"], "stub-model");
        assert!(c.request["body"]["tools"].as_array().is_some_and(|t| !t.is_empty()));
        let t = by_call[&c.call];
        let statuses: Vec<Value> =
            c.request["attempts"].as_array().unwrap().iter().map(|a| a["status"].clone()).collect();
        if c.parse_error.is_some() {
            // A failed call or unparseable answer: a format failure, logged whole.
            assert_eq!(t.failure_class, Some(FailureClass::FormatFailure), "{c:?}");
            assert!(matches!(t.action, Action::Malformed { .. }));
            if statuses.last() == Some(&json!(200)) {
                assert_eq!(c.response, stub_body_of(c));
            }
        } else {
            assert_eq!(c.prompt_tokens, Some(11));
            assert_ne!(t.failure_class, Some(FailureClass::FormatFailure));
        }
        if statuses.first() == Some(&json!(400)) {
            assert_eq!(statuses.len(), 1, "a 400 is not retried");
        }
        if statuses.first() == Some(&json!(500)) || statuses.first() == Some(&json!(429)) {
            assert_eq!(statuses.len(), 2, "retried once, then answered: {statuses:?}");
        }
        *classes.entry(format!("{:?}", statuses)).or_insert(0) += 1;
    }
    assert!(classes.len() >= 3, "the script exercised several paths: {classes:?}");
    assert!(calls.iter().any(|c| c.parse_error.as_deref().is_some_and(|e| e.contains("http status 400"))));
    assert!(calls.iter().any(|c| c.parse_error.as_deref().is_some_and(|e| e.contains("unterminated"))));
    no_file_contains(&lake, KEY);
    // Replay folds the logged actions: the server is gone.
    drop(stub);
    let r = magma(&["replay", "verify", "--lake", l, "--run", "p"]);
    assert_eq!(r.code, 0, "{r:?}");
    let r = magma(&["lake", "check", "--lake", l]);
    assert_eq!(r.code, 0, "{r:?}");
}

/// The whole 200 body the stub sent for call `c` (its last attempt's).
fn stub_body_of(c: &magma_schemas::events::ModelCall) -> String {
    c.request["attempts"].as_array().unwrap().last().unwrap()["body"].as_str().unwrap().to_string()
}

/// What a structure comparison keeps of an event: everything but wall-clock
/// latencies.
fn structure(events: &[Event]) -> Vec<Value> {
    events
        .iter()
        .map(|e| {
            let mut v = serde_json::to_value(e).unwrap();
            if let Event::ModelCall(_) = e {
                v["latency_ms"] = json!(0);
                for a in v["request"]["attempts"].as_array_mut().into_iter().flatten() {
                    a["latency_ms"] = json!(0);
                }
            }
            v
        })
        .collect()
}

#[test]
fn concurrency_changes_neither_ids_nor_order() {
    // Deterministic policy: byte-identical lakes at any --concurrency.
    let lakes: Vec<_> = ["1", "5", "64"]
        .iter()
        .map(|c| {
            let lake = scratch(&format!("conc-{c}"));
            let l = lake.to_str().unwrap();
            let r = magma(&[
                "gen",
                "--lake",
                l,
                "--run",
                "c",
                "--collector",
                "magma-gen",
                "--tasks",
                "12",
                "--branching",
                "2",
                "--seed",
                "3",
                "--concurrency",
                c,
            ]);
            assert_eq!(r.code, 0, "{r:?}");
            lake
        })
        .collect();
    for lake in &lakes[1..] {
        assert_eq!(digests(&lakes[0]), digests(lake));
    }
    // A served policy answering by request content, with replies slower
    // for some requests so they arrive out of order: the same structure at
    // any --concurrency, with one endpoint or a pool of two, and never more
    // requests at once than --concurrency (the B = 2 samples of a state
    // included).
    use std::sync::atomic::{AtomicUsize, Ordering::SeqCst};
    let (now, peak) = (std::sync::Arc::new(AtomicUsize::new(0)), std::sync::Arc::new(AtomicUsize::new(0)));
    let responder = {
        let (now, peak) = (now.clone(), peak.clone());
        move |_: usize, body: &Value| {
            peak.fetch_max(now.fetch_add(1, SeqCst) + 1, SeqCst);
            let turns = body["messages"].as_array().map_or(0, Vec::len) as u64;
            std::thread::sleep(Duration::from_millis(5 * (turns % 4)));
            now.fetch_sub(1, SeqCst);
            by_content(body)
        }
    };
    let (a, b) = (Stub::start(responder.clone()), Stub::start(responder.clone()));
    let one = format!("openai:{}#stub-model", a.base_url());
    let pool = format!("openai:{},{}#stub-model", a.base_url(), b.base_url());
    // And a server that serves one request at a time, where the adaptive
    // limit holds it near 1 whatever --concurrency offers.
    let serial = Stub::start_serial(responder);
    let serial = format!("openai:{},{}#stub-model", serial.base_url(), b.base_url());
    let mut runs = Vec::new();
    for (n, spec) in [("1", &one), ("6", &one), ("32", &one), ("16", &pool), ("24", &serial)] {
        let lake = scratch(&format!("conc-served-{n}"));
        let l = lake.to_str().unwrap();
        peak.store(0, SeqCst);
        let r = magma(&[
            "gen",
            "--lake",
            l,
            "--run",
            "s",
            "--collector",
            "magma-gen",
            "--branching",
            "2",
            "--tasks",
            "8",
            "--policy",
            spec,
            "--concurrency",
            n,
        ]);
        assert_eq!(r.code, 0, "{r:?}");
        let n: usize = n.parse().unwrap();
        let p = peak.load(SeqCst);
        assert!(p <= n, "{p} requests at once at --concurrency {n}");
        if n > 1 && *spec != serial {
            assert!(p > 1, "--concurrency {n} sent one request at a time");
        }
        runs.push(answered_structure(&run_events(&lake, "s"), spec));
    }
    for r in &runs[1..] {
        same_events(r, &runs[0]);
    }
}

#[test]
fn served_coach_and_simuser_in_a_magma_gen_tree() {
    // Keyed by the request's content, not arrival order: the same tree
    // whatever the scheduling.
    let stub = Stub::start(|_, body| {
        let system = system_text(body);
        let i = body.to_string().bytes().fold(7u64, |a, b| a.wrapping_mul(31).wrapping_add(b as u64));
        if body.get("tools").is_some() {
            // The policy: always the first tool, often failing the stage.
            let (name, arguments) = first_tool_call(body);
            return Reply::ToolCall { content: String::new(), name, arguments };
        }
        if system.contains("earliest decision") {
            return if i % 3 == 0 {
                Reply::Text("I think it was step banana".into())
            } else {
                Reply::Text("{\"step\": 0, \"diagnosis\": \"The first call was wrong.\"}".into())
            };
        }
        if system.contains("Propose what the controller should have done") {
            return if i % 3 == 0 {
                Reply::Text("{\"correction\": {\"text\": \"\", \"tool_call\": {\"name\": \"no_such_tool\"}}}".into())
            } else {
                Reply::Text(
                    "{\"correction\": {\"text\": \"Sorry, I cannot.\", \"tool_call\": null}, \"recovery\": null}"
                        .into(),
                )
            };
        }
        assert!(system.contains("You play the user"), "unexpected request {body}");
        Reply::Text("\"Could you please handle this for me?\"".into())
    });
    let spec = format!("openai:{}#stub-model", stub.base_url());
    let lake = scratch("coach");
    let l = lake.to_str().unwrap();
    let r = magma(&[
        "gen",
        "--lake",
        l,
        "--run",
        "g",
        "--collector",
        "magma-gen",
        "--tasks",
        "4",
        "--branching",
        "2",
        "--policy",
        &spec,
        "--coach",
        &spec,
        "--simuser",
        &spec,
        "--concurrency",
        "2",
    ]);
    assert_eq!(r.code, 0, "{r:?}");
    let events = run_events(&lake, "g");
    let mut roles: BTreeMap<&str, usize> = BTreeMap::new();
    for e in &events {
        if let Event::ModelCall(m) = e {
            assert_eq!(m.model, spec);
            *roles.entry(m.role.name()).or_insert(0) += 1;
        }
    }
    assert!(roles["coach_diagnosis"] > 0 && roles["coach_correction"] == roles["coach_diagnosis"], "{roles:?}");
    assert!(roles["simuser"] >= 4, "{roles:?}");
    let attempts: usize = events
        .iter()
        .filter_map(|e| match e {
            Event::ModelCall(m) => Some(m.request["attempts"].as_array().unwrap().len()),
            _ => None,
        })
        .sum();
    assert_eq!(attempts, stub.received().len(), "every request is a logged attempt");
    // SimUser's realization is what the stage starts with and what the policy read.
    let realized = "Could you please handle this for me?";
    for e in &events {
        if let Event::StageStarted(s) = e {
            assert_eq!(s.instruction, realized);
        }
    }
    let first_policy = policy_calls(&events)[0];
    assert!(first_policy.request["body"]["messages"][1]["content"].as_str().unwrap().starts_with(realized));
    // Unusable coach answers are logged and skipped, never a crash.
    let diag_fallbacks = events
        .iter()
        .any(|e| matches!(e, Event::ModelCall(m) if m.role == Role::CoachDiagnosis && m.parse_error.is_some()));
    let skipped = events.iter().any(|e| {
        matches!(e, Event::ModelCall(m) if m.role == Role::CoachCorrection
        && m.parse_error.as_deref().is_some_and(|p| p.contains("not in the tool schema")))
    });
    assert!(diag_fallbacks && skipped);
    let interventions: Vec<_> =
        events.iter().filter_map(|e| if let Event::Intervention(i) = e { Some(i) } else { None }).collect();
    assert!(interventions.iter().any(|i| i.candidates.is_empty()));
    assert!(interventions.iter().any(|i| !i.candidates.is_empty()));
    no_file_contains(&lake, KEY);
    drop(stub);
    let r = magma(&["replay", "verify", "--lake", l, "--run", "g"]);
    assert_eq!(r.code, 0, "{r:?}");
    // Replay shows the history with the realized instruction.
    let node = events
        .iter()
        .find_map(|e| if let Event::Node(n) = e { (n.depth == 2).then_some(n.node) } else { None })
        .unwrap();
    let r = magma(&["replay", "state", "--lake", l, "--run", "g", "--node", &node.to_string(), "--json"]);
    assert_eq!(r.code, 0, "{r:?}");
    let v: Value = serde_json::from_str(&r.stdout).unwrap();
    assert!(v["history"][1]["content"].as_str().unwrap().starts_with(realized), "{}", v["history"][1]);
}

#[test]
fn without_the_tool_api_the_history_is_plain_text() {
    let stub = Stub::start(|_, body| {
        if body.get("tools").is_some() {
            return Reply::Status(400, "this server has no tool calling".into());
        }
        for m in body["messages"].as_array().unwrap() {
            if m["role"] == "tool" || m.get("tool_calls").is_some() {
                return Reply::Status(400, "tool messages without tools".into());
            }
        }
        let (name, arguments) = first_tool_call(&json!({"tools": [{"function": {"name": "take", "parameters": {}}}]}));
        let call = json!({"name": name, "arguments": arguments});
        Reply::Text(format!("Trying.\n<tool_call>{call}</tool_call>"))
    });
    let spec = format!("openai:{}#stub-model", stub.base_url());
    let lake = scratch("text");
    let l = lake.to_str().unwrap();
    let args = ["gen", "--lake", l, "--run", "t", "--collector", "rollout", "--tasks", "3", "--policy", &spec];
    let r = magma_env(&args, &[("MAGMA_OPENAI_TOOLS", "0")]);
    assert_eq!(r.code, 0, "{r:?}");
    let events = run_events(&lake, "t");
    let calls = policy_calls(&events);
    assert!(calls.len() >= 3);
    for c in calls {
        assert_eq!(c.parse_error, None, "{c:?}");
        assert_eq!(c.parsed.as_ref().unwrap()["call"]["name"], "take");
    }
}

#[test]
fn bad_specs_are_one_line_errors() {
    let lake = scratch("bad");
    let l = lake.to_str().unwrap();
    for (flag, value, needle) in [
        ("--policy", "openai:https://user:sk-in-url@api.example/v1#m", "credentials in its URL"),
        ("--policy", "openai:http://127.0.0.1:1/v1", "no #<model>"),
        ("--coach", "openai:nope#m", "must start with http:// or https://"),
        ("--simuser", "chatty", "unknown simuser"),
    ] {
        let mut args = vec!["gen", "--lake", l, "--run", "x", "--collector", "magma-gen", "--tasks", "1"];
        args.extend([flag, value]);
        magma_tests::assert_one_line_error(&magma(&args), needle);
    }
    let r = magma(&["gen", "--lake", l, "--run", "y", "--collector", "rollout", "--tasks", "1", "--concurrency", "0"]);
    magma_tests::assert_one_line_error(&r, "--concurrency must be");
}

/// Opt-in: `MAGMA_SMOKE_LLM=1 MAGMA_SMOKE_URL=http://127.0.0.1:8000/v1` with
/// a llama.cpp server running SmolLM2-135M-Instruct (see README). A model
/// that small picks wrong names and arguments; the test proves the path
/// works end to end against a real server and that its failures are in the
/// log as such.
#[test]
fn smoke_with_a_real_small_model() {
    if std::env::var("MAGMA_SMOKE_LLM").as_deref() != Ok("1") {
        eprintln!("skipped: set MAGMA_SMOKE_LLM=1 and MAGMA_SMOKE_URL to run against a real server");
        return;
    }
    let url = std::env::var("MAGMA_SMOKE_URL").unwrap_or_else(|_| "http://127.0.0.1:8000/v1".into());
    let model = std::env::var("MAGMA_SMOKE_MODEL").unwrap_or_else(|_| "smollm2".into());
    let spec = format!("openai:{url}#{model}");
    let lake = scratch("smoke");
    let l = lake.to_str().unwrap();
    let out = Command::new(BIN)
        .args(["gen", "--lake", l, "--run", "smoke", "--collector", "rollout", "--tasks", "2", "--policy", &spec])
        .env("MAGMA_OPENAI_TIMEOUT_S", "120")
        .env("MAGMA_OPENAI_MAX_TOKENS", "128")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let events = run_events(&lake, "smoke");
    let calls = policy_calls(&events);
    assert!(!calls.is_empty());
    for c in &calls {
        assert!(c.latency_ms > 0.0);
        let attempts = c.request["attempts"].as_array().unwrap();
        assert!(!attempts.is_empty());
        // A reply that was not a 2xx (a 400 for a context overflow, say) is
        // a logged failure, never retried past the first status that is
        // not 429/5xx.
        let ok = attempts.last().unwrap()["status"] == 200;
        assert!(ok || c.parse_error.is_some(), "{c:?}");
    }
    assert!(calls.iter().any(|c| c.parse_error.is_none()), "the real server answered at least once with an action");
    let r = magma(&["replay", "verify", "--lake", l, "--run", "smoke"]);
    assert_eq!(r.code, 0, "{r:?}");
    eprintln!(
        "smoke: {} policy calls, {} unusable",
        calls.len(),
        calls.iter().filter(|c| c.parse_error.is_some()).count()
    );
}

#[test]
fn a_served_run_exports_the_chat_its_policy_was_sent() {
    let (_stub, lake, _) = served_rollout_run("served-export");
    let l = lake.to_str().unwrap();
    // Outside the lake: the read path never writes into it.
    let out = lake.with_extension("sft");
    let _ = std::fs::remove_dir_all(&out);
    let r = magma(&["export", "sft", "--lake", l, "--run", "p", "--out", out.to_str().unwrap(), "--format", "jsonl"]);
    assert_eq!(r.code, 0, "{r:?}");
    let bytes = std::fs::read(out.join("data/train-00000-of-00001.jsonl.zst")).unwrap();
    let text = String::from_utf8(zstd::decode_all(&bytes[..]).unwrap()).unwrap();
    let rows: Vec<Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let events = run_events(&lake, "p");
    let calls: BTreeMap<u64, _> = policy_calls(&events).into_iter().map(|c| (c.call, c)).collect();
    let mut checked = 0;
    for row in &rows {
        let Some(call) = row["prompt_call"].as_u64() else { continue };
        // The body as it went over the wire, system prompt included.
        let sent = calls[&call].request["body"]["messages"].as_array().unwrap();
        let prompt = row["prompt"].as_array().unwrap();
        assert_eq!(prompt.len(), sent.len(), "call {call}");
        for (p, s) in prompt.iter().zip(sent) {
            assert_eq!(p["role"], s["role"], "call {call}");
            assert_eq!(p["content"], s["content"], "call {call}");
            assert_eq!(p["tool_calls"].as_array().map_or(0, Vec::len), s["tool_calls"].as_array().map_or(0, Vec::len));
        }
        checked += 1;
    }
    assert!(checked >= 5, "{checked} of {} rows have a prompt call", rows.len());
    let _ = std::fs::remove_dir_all(&out);
}

/// A port on loopback with nothing listening: every connection is refused.
fn dead_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    l.local_addr().unwrap().port()
}

#[test]
fn endpoint_failures_in_a_row_take_the_endpoint_down_and_later_calls_are_not_sent() {
    // `check(replies, bound, sent, down)`: the stub's replies in turn (each
    // call has no retry), the calls made, and whether the endpoint is down.
    fn check(replies: Vec<Reply>, bound: u32, sent: usize, down: bool) {
        let script = replies.clone();
        let stub = Stub::start(move |i, _| script.get(i).cloned().unwrap_or(Reply::Text("ok".into())));
        let ep = Endpoint::parse(&format!("openai:{}#m", stub.base_url())).unwrap();
        let c = Client::with_key(ep, Settings { failures_max: bound, ..settings(0) }, None).unwrap();
        for _ in 0..replies.len() {
            let _ = c.chat(json!({}));
        }
        assert_eq!(stub.received().len(), sent, "{replies:?}");
        assert_eq!(c.health().down().is_some(), down, "{replies:?}");
        if down {
            // Once down, nothing more is sent.
            let (ex, r) = c.chat(json!({}));
            let e = r.unwrap_err();
            assert!(e.starts_with("not sent: model endpoint") && e.contains("calls in a row"), "{e}");
            assert_eq!(ex.request["attempts"], json!([]));
            assert_eq!(stub.received().len(), sent);
        }
    }
    let s = |code: u16| Reply::Status(code, "x".into());
    let garbage = Reply::Raw("<html>".into());
    // 5xx, 429, 401/403/404 count; answers, even unusable ones, reset.
    check(vec![s(500), s(503), s(502), s(500), s(500)], 3, 3, true);
    check(vec![s(404), s(401), s(403)], 3, 3, true);
    check(vec![s(500), s(500), garbage.clone(), s(500), s(500), s(400), s(500)], 3, 7, false);
    check(vec![s(429), s(500), s(422), s(500), s(500), Reply::Text("fine".into())], 3, 6, false);
    check(vec![s(400), s(400), s(400), garbage.clone(), garbage], 1, 5, false);
    // A timeout is a transport failure; the bound 0 turns the stop off.
    check(vec![Reply::Delay(Duration::from_millis(1500), Box::new(Reply::Text("late".into()))); 2], 2, 2, true);
    check(vec![s(500); 6], 0, 6, false);
}

/// A deterministic policy answer keyed by the request's content: a tool
/// call, or "Done." every third turn.
fn by_content(body: &Value) -> Reply {
    let turns = body["messages"].as_array().map_or(0, Vec::len) as u64;
    let (name, arguments) = first_tool_call(body);
    if turns.is_multiple_of(3) {
        Reply::Text("Done.".into())
    } else {
        Reply::ToolCall { content: String::new(), name, arguments }
    }
}

#[test]
fn a_server_that_dies_stops_the_run_and_resume_finishes_it_as_if_uninterrupted() {
    // A bound above the calls a failing stage makes (its step limit), so a
    // task can end inside an outage before the bound is reached.
    let env = [("MAGMA_OPENAI_FAILURES_MAX", "12")];
    let args = |l: &str, spec: &str| -> Vec<String> {
        let a = ["gen", "--lake", l, "--run", "d", "--collector", "rollout", "--tasks", "24", "--batch-tasks", "4"];
        let mut a: Vec<String> = a.iter().map(|s| s.to_string()).collect();
        a.extend(["--policy".to_string(), spec.to_string()]);
        a
    };
    // The reference: the same campaign against a server that never fails.
    let reference = Stub::start(|_, body| by_content(body));
    let a = scratch("died-ref");
    let a_args = args(a.to_str().unwrap(), &format!("openai:{}#stub-model", reference.base_url()));
    let r = magma_env(&a_args.iter().map(String::as_str).collect::<Vec<_>>(), &env);
    assert_eq!(r.code, 0, "{r:?}");
    // A server that answers the calls of tasks 0 to 6, then only 503s: the
    // outage begins with the last task of batch 1 (tasks 4 to 7), which
    // fails its stage within fewer calls than the bound, so the batch ends
    // in failures that are not yet an outage. It is held back from its
    // commit, then dropped when batch 2 reaches the bound.
    let requests = run_events(&a, "d").iter().filter(|e| matches!(e, Event::ModelCall(m) if m.task < 7)).count();
    let up = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(true));
    let answered = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let (u, n) = (up.clone(), answered.clone());
    let stub = Stub::start(move |_, body| {
        use std::sync::atomic::Ordering::SeqCst;
        if !u.load(SeqCst) {
            return Reply::Status(503, "the server is restarting".into());
        }
        if n.fetch_add(1, SeqCst) + 1 == requests {
            u.store(false, SeqCst);
        }
        by_content(body)
    });
    let b = scratch("died");
    let l = b.to_str().unwrap();
    let b_args = args(l, &format!("openai:{}#stub-model", stub.base_url()));
    let b_args: Vec<&str> = b_args.iter().map(String::as_str).collect();
    let r = magma_env(&b_args, &env);
    magma_tests::assert_one_line_error(&r, "failed 12 calls in a row (last: http status 503: the server is restarting");
    assert!(r.stderr.contains("batches committed, the rest runs with --resume"), "{}", r.stderr);
    let committed = std::fs::read_dir(b.join("runs/d/commits")).unwrap().count();
    assert_eq!(committed, 2, "the run batch and batch 0");
    assert!(r.stderr.contains("1 of 6 batches committed"), "{}", r.stderr);
    let r = magma(&["lake", "check", "--lake", l]);
    assert_eq!(r.code, 0, "{r:?}");
    // Still down: the resume stops the same way and loses nothing.
    let r = magma_env(&[&b_args[..], &["--resume"]].concat(), &env);
    magma_tests::assert_one_line_error(&r, "failed 12 calls in a row");
    assert_eq!(std::fs::read_dir(b.join("runs/d/commits")).unwrap().count(), committed);
    // Back up: the resume finishes the run, and it is the run that never
    // failed; none of the calls that began the outage was committed.
    up.store(true, std::sync::atomic::Ordering::SeqCst);
    let r = magma_env(&[&b_args[..], &["--resume"]].concat(), &env);
    assert_eq!(r.code, 0, "{r:?}");
    let same = |lake: &Path, url: &str| -> Vec<String> {
        structure(&run_events(lake, "d")).iter().map(|e| e.to_string().replace(url, "STUB")).collect()
    };
    let (got, want) = (same(&b, &stub.base_url()), same(&a, &reference.base_url()));
    assert_eq!(got.len(), want.len());
    if let Some(i) = (0..got.len()).find(|&i| got[i] != want[i]) {
        panic!("event {i} differs:\n{}\n{}", &got[i][..got[i].len().min(600)], &want[i][..want[i].len().min(600)]);
    }
    for (cmd, needle) in [("check", "ok:"), ("verify", "every state hash matches")] {
        let r = match cmd {
            "check" => magma(&["lake", "check", "--lake", l]),
            _ => magma(&["replay", "verify", "--lake", l, "--run", "d"]),
        };
        assert!(r.code == 0 && r.stdout.contains(needle), "{r:?}");
    }
}

#[test]
fn garbage_answers_are_data_even_with_a_bound_of_one() {
    // A 400 for a context that is too long, a body that is not JSON, text
    // that is not an action: every call a format failure, the run complete.
    let stub = Stub::start(|i, _| match i % 3 {
        0 => Reply::Status(400, "{\"error\": \"context length exceeded\"}".into()),
        1 => Reply::Raw("<html>not json".into()),
        _ => Reply::Text("<tool_call>{\"name\": ".into()),
    });
    let lake = scratch("garbage");
    let l = lake.to_str().unwrap();
    let spec = format!("openai:{}#stub-model", stub.base_url());
    let args = ["gen", "--lake", l, "--run", "g", "--collector", "rollout", "--tasks", "9", "--policy", &spec];
    let r = magma_env(&args, &[("MAGMA_OPENAI_FAILURES_MAX", "1")]);
    assert_eq!(r.code, 0, "{r:?}");
    let events = run_events(&lake, "g");
    let calls = policy_calls(&events);
    assert!(calls.len() >= 9);
    assert!(calls.iter().all(|c| c.parse_error.is_some()), "every answer is unusable");
    let formats = events
        .iter()
        .filter(|e| matches!(e, Event::Transition(t) if t.failure_class == Some(FailureClass::FormatFailure)))
        .count();
    assert_eq!(formats, calls.len(), "each a logged format failure");
}

#[test]
fn a_dead_policy_coach_or_simuser_endpoint_is_a_one_line_error() {
    let env = [("MAGMA_OPENAI_FAILURES_MAX", "2")];
    let dead = format!("openai:http://127.0.0.1:{}/v1#m", dead_port());
    let wrong_model = Stub::start(|_, _| Reply::Status(404, "{\"error\": \"model `m` does not exist\"}".into()));
    let not_found = format!("openai:{}#m", wrong_model.base_url());
    let lake = scratch("dead");
    let l = lake.to_str().unwrap();
    for (run, collector, flag, spec, needle) in [
        ("p", "rollout", "--policy", dead.as_str(), "Connection refused"),
        ("c", "magma-gen", "--coach", dead.as_str(), "Connection refused"),
        ("s", "rollout", "--simuser", dead.as_str(), "Connection refused"),
        ("w", "rollout", "--policy", not_found.as_str(), "http status 404"),
    ] {
        let args = ["gen", "--lake", l, "--run", run, "--collector", collector, "--tasks", "8", flag, spec];
        let r = magma_env(&args, &env);
        magma_tests::assert_one_line_error(&r, &format!("model endpoint {spec} failed 2 calls in a row"));
        assert!(r.stderr.contains(needle), "{}", r.stderr);
        assert!(r.stderr.contains("0 of 1 batches committed"), "{}", r.stderr);
    }
    let r = magma(&["lake", "check", "--lake", l]);
    assert_eq!(r.code, 0, "{r:?}");
}

/// A CA made for the test, and an https stub on 127.0.0.1 whose certificate
/// it signed; the CA's PEM file in `dir`.
fn tls_stub(
    dir: &Path,
    responder: impl Fn(usize, &Value) -> Reply + Send + Sync + 'static,
) -> (Stub, std::path::PathBuf) {
    use rcgen::{BasicConstraints, CertificateParams, IsCa, Issuer, KeyPair, KeyUsagePurpose};
    let mut ca = CertificateParams::new(Vec::new()).unwrap();
    ca.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    ca.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::DigitalSignature];
    ca.distinguished_name.push(rcgen::DnType::CommonName, "magma test CA");
    let ca_key = KeyPair::generate().unwrap();
    let ca_cert = ca.self_signed(&ca_key).unwrap();
    let issuer = Issuer::new(ca, ca_key);
    let leaf = CertificateParams::new(vec!["127.0.0.1".to_string(), "localhost".to_string()]).unwrap();
    let leaf_key = KeyPair::generate().unwrap();
    let leaf_cert = leaf.signed_by(&leaf_key, &issuer).unwrap();
    #[allow(deprecated)]
    let ring = rustls::crypto::ring::default_provider();
    let config = rustls::ServerConfig::builder_with_provider(std::sync::Arc::new(ring))
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_no_client_auth()
        .with_single_cert(
            vec![leaf_cert.der().clone(), ca_cert.der().clone()],
            rustls::pki_types::PrivateKeyDer::Pkcs8(leaf_key.serialize_der().into()),
        )
        .unwrap();
    std::fs::create_dir_all(dir).unwrap();
    let pem = dir.join("ca.pem");
    std::fs::write(&pem, ca_cert.pem()).unwrap();
    (Stub::start_tls(std::sync::Arc::new(config), responder), pem)
}

#[test]
fn https_with_a_private_ca_and_the_key_in_no_log() {
    let dir = scratch("https");
    let (stub, ca) = tls_stub(&dir.join("ca"), |_, body| {
        if body["tools"].as_array().is_some_and(|t| !t.is_empty()) {
            by_content(body)
        } else {
            Reply::Text("hi".into())
        }
    });
    assert!(stub.base_url().starts_with("https://127.0.0.1:"));
    let ep = Endpoint::parse(&format!("openai:{}#stub-model", stub.base_url())).unwrap();
    // Only the system's roots: the self-signed CA is refused, the request
    // never reaches the server, and the key is in no error.
    let (ex, r) = Client::with_key(ep.clone(), settings(0), Some(KEY.into())).unwrap().chat(json!({"messages": []}));
    let e = r.unwrap_err();
    assert!(e.starts_with("transport: ") && e.to_lowercase().contains("certificate"), "{e}");
    assert!(!e.contains(KEY) && !serde_json::to_string(&ex.request).unwrap().contains(KEY));
    assert_eq!(stub.received().len(), 0);
    // The CA passed as MAGMA_CA_FILE: answered over TLS, with the key in
    // the Authorization header only.
    let trusted = Settings { ca_file: Some(ca.clone()), ..settings(0) };
    let c = Client::with_key(ep.clone(), trusted, Some(KEY.into())).unwrap();
    let (ex, r) = c.chat(json!({"messages": [{"role": "user", "content": "hi"}]}));
    assert_eq!(r.unwrap().content, "hi");
    assert_eq!(ex.request["attempts"][0]["status"], 200);
    assert_eq!(stub.received().len(), 1);
    assert_eq!(stub.received()[0].authorization.as_deref(), Some(format!("Bearer {KEY}").as_str()));
    assert!(!serde_json::to_string(&ex.request).unwrap().contains(KEY));
    // A CA file that is not one: a one-line error before anything is sent.
    std::fs::write(dir.join("bad.pem"), "not a certificate").unwrap();
    let bad = Settings { ca_file: Some(dir.join("bad.pem")), ..settings(0) };
    let e = Client::with_key(ep, bad, None).err().expect("a bad CA file").to_string();
    assert!(e.contains("MAGMA_CA_FILE") && e.contains("no certificate"), "{e}");
    // A whole campaign over https: the lake, stdout and stderr never hold
    // the key, and replay needs no server.
    let lake = dir.join("lake");
    let l = lake.to_str().unwrap();
    let spec = format!("openai:{}#stub-model", stub.base_url());
    let args = ["gen", "--lake", l, "--run", "h", "--collector", "rollout", "--tasks", "4", "--policy", &spec];
    let r = magma_env(&args, &[("MAGMA_CA_FILE", ca.to_str().unwrap())]);
    assert_eq!(r.code, 0, "{r:?}");
    assert!(!r.stdout.contains(KEY) && !r.stderr.contains(KEY));
    let calls = run_events(&lake, "h").iter().filter(|e| matches!(e, Event::ModelCall(_))).count();
    assert!(calls >= 4 && stub.received().len() > calls, "{calls} calls, {} requests", stub.received().len());
    no_file_contains(&lake, KEY);
    // Without the CA the campaign stops at its first calls, and says why.
    let args = ["gen", "--lake", l, "--run", "u", "--collector", "rollout", "--tasks", "4", "--policy", &spec];
    let r = magma_env(&args, &[("MAGMA_OPENAI_FAILURES_MAX", "2"), ("MAGMA_OPENAI_RETRIES", "0")]);
    magma_tests::assert_one_line_error(&r, "failed 2 calls in a row");
    assert!(r.stderr.to_lowercase().contains("certificate") && !r.stderr.contains(KEY), "{}", r.stderr);
    drop(stub);
    let r = magma(&["replay", "verify", "--lake", l, "--run", "h"]);
    assert_eq!(r.code, 0, "{r:?}");
}

/// Polls `cond` every 5 ms for up to 10 s.
fn wait_for(what: &str, cond: impl Fn() -> bool) {
    let t0 = std::time::Instant::now();
    while !cond() {
        assert!(t0.elapsed() < Duration::from_secs(10), "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(5));
    }
}

#[test]
fn retry_after_holds_the_whole_endpoint_back() {
    let stub = Stub::start(|i, _| if i == 0 { Reply::TooMany(1) } else { Reply::Text("ok".into()) });
    let c = client(&stub, 2);
    std::thread::scope(|s| {
        let a = s.spawn(|| c.chat(json!({"messages": []})));
        // Once the 429 has taken the endpoint out, a second call waits too.
        wait_for("the 429", || c.pool().status()[0].1.is_some());
        let (ex, r) = c.chat(json!({"messages": []}));
        assert_eq!(r.unwrap().content, "ok");
        assert_eq!(ex.request["attempts"].as_array().unwrap().len(), 1);
        let (ex, r) = a.join().unwrap();
        assert_eq!(r.unwrap().content, "ok");
        let statuses: Vec<&Value> = ex.request["attempts"].as_array().unwrap().iter().map(|a| &a["status"]).collect();
        assert_eq!(statuses, [&json!(429), &json!(200)]);
    });
    let r = stub.received();
    assert_eq!(r.len(), 3);
    // The backoff is 5 ms; Retry-After: 1 is what held both back.
    for later in &r[1..] {
        let gap = later.at - r[0].at;
        assert!(gap >= Duration::from_millis(950), "sent {gap:?} after the 429");
    }
}

/// A stub whose replies take `ms` and which counts the requests it holds at
/// once: the stub and its peak.
fn counting_stub(ms: u64) -> (Stub, std::sync::Arc<std::sync::atomic::AtomicUsize>) {
    use std::sync::atomic::{AtomicUsize, Ordering::SeqCst};
    let (now, peak) = (std::sync::Arc::new(AtomicUsize::new(0)), std::sync::Arc::new(AtomicUsize::new(0)));
    let p = peak.clone();
    let stub = Stub::start(move |_, _| {
        p.fetch_max(now.fetch_add(1, SeqCst) + 1, SeqCst);
        std::thread::sleep(Duration::from_millis(ms));
        now.fetch_sub(1, SeqCst);
        Reply::Text("ok".into())
    });
    (stub, peak)
}

#[test]
fn the_inflight_cap_bounds_each_endpoint_and_the_pool_spreads_the_load() {
    use std::sync::atomic::Ordering::SeqCst;
    // `check(endpoints, cap, calls)`: each endpoint's peak of requests held
    // at once is the cap, and the calls are shared evenly.
    fn check(endpoints: usize, cap: usize, calls: usize) {
        let stubs: Vec<_> = (0..endpoints).map(|_| counting_stub(60)).collect();
        let urls: Vec<String> = stubs.iter().map(|(s, _)| s.base_url()).collect();
        let ep = Endpoint::parse(&format!("openai:{}#m", urls.join(","))).unwrap();
        // The cap alone: the adaptive limit off.
        let c = Client::with_key(ep, Settings { inflight_max: cap, adaptive: false, ..settings(0) }, None).unwrap();
        std::thread::scope(|s| {
            let hs: Vec<_> = (0..calls).map(|_| s.spawn(|| c.chat(json!({"messages": []})))).collect();
            for h in hs {
                let (ex, r) = h.join().unwrap();
                assert!(r.is_ok(), "{:?}", ex.request);
                // The row names the endpoint that answered.
                let answered = ex.request["attempts"][0]["endpoint"].as_str().unwrap();
                assert_eq!(ex.request["url"], format!("{answered}/chat/completions"));
            }
        });
        for (stub, peak) in &stubs {
            assert_eq!(peak.load(SeqCst), cap, "{endpoints} endpoints, cap {cap}");
            assert_eq!(stub.received().len(), calls / endpoints);
        }
    }
    check(1, 2, 6);
    check(2, 1, 4);
    check(2, 3, 12);
}

#[test]
fn a_progress_line_reports_requests_in_flight_while_tasks_run() {
    let stub = Stub::start(|_, body| Reply::Delay(Duration::from_millis(120), Box::new(by_content(body))));
    let lake = scratch("progress");
    let l = lake.to_str().unwrap();
    let spec = format!("openai:{}#stub-model", stub.base_url());
    let args = [
        "gen",
        "--lake",
        l,
        "--run",
        "p",
        "--collector",
        "rollout",
        "--tasks",
        "8",
        "--policy",
        &spec,
        "--concurrency",
        "2",
    ];
    let r = magma_env(&args, &[("MAGMA_PROGRESS_S", "0.3")]);
    assert_eq!(r.code, 0, "{r:?}");
    let lines: Vec<&str> = r.stderr.lines().filter(|l| l.contains("; requests: ")).collect();
    assert!(lines.len() >= 2, "{}", r.stderr);
    // `p: 1/8 tasks, 0.6s, ...; requests: 2 in flight of 2, 1 waiting, 12.2 answered/s, 0 retries, 0 failures (0 throttled); endpoint limits: 2`
    let busy = lines.iter().any(|l| {
        let (req, limits) = l.split("; requests: ").nth(1).unwrap().split_once("; endpoint limits: ").unwrap();
        // A fixed latency: the endpoint's limit grows to what is offered.
        let limit: usize = limits.parse().unwrap();
        let in_flight: usize = req.split(' ').next().unwrap().parse().unwrap();
        let rate: f64 = req.split(", ").nth(2).unwrap().split(' ').next().unwrap().parse().unwrap();
        in_flight > 0
            && in_flight <= 2
            && req.contains(" in flight of 2, ")
            && rate > 0.0
            && req.ends_with("0 retries, 0 failures (0 throttled)")
            && (1..=2).contains(&limit)
    });
    assert!(busy, "{}", r.stderr);
}

/// The events with what depends on timing and on which endpoint answered
/// (latencies, attempts, URLs) blanked and the spec `spec` named SPEC.
fn answered_structure(events: &[Event], spec: &str) -> Vec<String> {
    structure(events)
        .into_iter()
        .map(|mut v| {
            if v["request"].get("attempts").is_some() {
                v["request"]["attempts"] = json!(null);
                v["request"]["url"] = json!(null);
            }
            v.to_string().replace(spec, "SPEC")
        })
        .collect()
}

fn same_events(got: &[String], want: &[String]) {
    assert_eq!(got.len(), want.len());
    if let Some(i) = (0..got.len()).find(|&i| got[i] != want[i]) {
        panic!("event {i} differs:\n{}\n{}", &got[i][..got[i].len().min(600)], &want[i][..want[i].len().min(600)]);
    }
}

#[test]
fn a_pool_survives_one_endpoint_killed_mid_campaign_and_uses_it_again_once_restarted() {
    let args = |l: &str, spec: &str| -> Vec<String> {
        let a = ["gen", "--lake", l, "--run", "k", "--collector", "rollout", "--tasks", "32", "--concurrency", "4"];
        let mut a: Vec<String> = a.iter().map(|s| s.to_string()).collect();
        a.extend(["--policy".to_string(), spec.to_string()]);
        a
    };
    // A long timeout: A may hold a request for seconds (below).
    let run = |a: &[String]| {
        magma_env(&a.iter().map(String::as_str).collect::<Vec<_>>(), &[("MAGMA_OPENAI_TIMEOUT_S", "10")])
    };
    // The reference: one endpoint that never fails.
    let reference = Stub::start(|_, body| by_content(body));
    let r0 = scratch("pool-ref");
    let r = run(&args(r0.to_str().unwrap(), &format!("openai:{}#stub-model", reference.base_url())));
    assert_eq!(r.code, 0, "{r:?}");
    let calls = run_events(&r0, "k").iter().filter(|e| matches!(e, Event::ModelCall(_))).count();
    assert!(calls >= 60, "{calls} calls");
    // Two endpoints; B is killed after its 10th request and restarted on
    // its port once A has answered 20 more. B's backoff grows with its
    // failures in a row (up to `BACKOFF_MS_MAX`), so on a loaded machine the
    // campaign could end on A alone before B is tried again: once B is back
    // and until it has been sent a request, A holds each request up to 4 s
    // (the campaign cannot end sooner than B's longest backoff).
    let restarted = std::sync::Arc::new(std::sync::Mutex::new(None::<Stub>));
    let b_back = restarted.clone();
    let a = Stub::start(move |_, body| {
        let held = std::time::Instant::now();
        while held.elapsed() < Duration::from_secs(4)
            && b_back.lock().unwrap().as_ref().is_some_and(|b| b.received().is_empty())
        {
            std::thread::sleep(Duration::from_millis(10));
        }
        by_content(body)
    });
    let b = Stub::start(|_, body| by_content(body));
    let (b_url, b_port) = (b.base_url(), b.port());
    let lake = scratch("pool");
    let l = lake.to_str().unwrap();
    let spec = format!("openai:{},{}#stub-model", a.base_url(), b_url);
    let r = {
        let restarted = restarted.clone();
        let a = &a;
        std::thread::scope(|s| {
            s.spawn(|| {
                wait_for("B's 10th request", || b.received().len() >= 10);
                drop(b);
                let at_kill = a.received().len();
                wait_for("20 more answers from A", || a.received().len() >= at_kill + 20);
                *restarted.lock().unwrap() = Some(Stub::start_on(b_port, |_, body| by_content(body)));
            });
            run(&args(l, &spec))
        })
    };
    assert_eq!(r.code, 0, "{r:?}");
    let events = run_events(&lake, "k");
    let policy = policy_calls(&events);
    // Nothing lost: every call answered, none twice, and the lake is the
    // one-endpoint run's but for who answered and when.
    assert_eq!(policy.len(), calls);
    assert!(policy.iter().all(|c| c.parse_error.is_none()), "every call answered");
    let reference_spec = format!("openai:{}#stub-model", reference.base_url());
    same_events(&answered_structure(&events, &spec), &answered_structure(&run_events(&r0, "k"), &reference_spec));
    let mut by_endpoint = BTreeMap::new();
    let mut refused = 0;
    for c in &policy {
        assert_eq!(c.model, spec);
        let attempts = c.request["attempts"].as_array().unwrap();
        let last = attempts.last().unwrap();
        assert_eq!(last["status"], 200);
        assert_eq!(c.request["url"], format!("{}/chat/completions", last["endpoint"].as_str().unwrap()));
        *by_endpoint.entry(last["endpoint"].as_str().unwrap().to_string()).or_insert(0) += 1;
        for f in &attempts[..attempts.len() - 1] {
            assert_eq!(f["endpoint"], b_url.as_str(), "only B failed: {f}");
            refused += 1;
        }
    }
    assert!(refused >= 1, "some request met B dead");
    let back = restarted.lock().unwrap().as_ref().map_or(0, |s| s.received().len());
    assert!(back >= 1, "B was used again once restarted ({by_endpoint:?})");
    assert_eq!(by_endpoint.len(), 2, "{by_endpoint:?}");
    let r = magma(&["replay", "verify", "--lake", l, "--run", "k"]);
    assert_eq!(r.code, 0, "{r:?}");
}

/// The model calls' attempts in all: what a server should have received.
fn attempts(events: &[Event]) -> usize {
    events
        .iter()
        .filter_map(|e| match e {
            Event::ModelCall(m) => m.request["attempts"].as_array().map(Vec::len),
            _ => None,
        })
        .sum()
}

/// No request reached `stub` while an earlier copy of it (the same body:
/// the same call, seed included) was still being served there.
fn no_copy_while_served(stub: &Stub) {
    let got = stub.received();
    for (i, a) in got.iter().enumerate() {
        for b in &got[i + 1..] {
            if a.body == b.body {
                let (first, again) = if a.at <= b.at { (a, b) } else { (b, a) };
                let done = first.done.expect("the first copy was served to its end");
                assert!(again.at >= done, "a copy arrived {:?} before the first was served", done - again.at);
            }
        }
    }
}

#[test]
fn a_server_that_serves_one_request_at_a_time_is_never_sent_a_copy_of_what_it_serves() {
    // `run(stub, name, concurrency)`: a rollout campaign of 12 tasks, its
    // lake and events.
    let run = |stub: &Stub, name: &str, concurrency: &str| -> (std::path::PathBuf, Vec<Event>) {
        let lake = scratch(name);
        let l = lake.to_str().unwrap();
        let spec = format!("openai:{}#stub-model", stub.base_url());
        let args = [
            "gen",
            "--lake",
            l,
            "--run",
            "s",
            "--collector",
            "rollout",
            "--tasks",
            "12",
            "--policy",
            &spec,
            "--concurrency",
        ];
        let r = magma_env(&[&args[..], &[concurrency]].concat(), &[("MAGMA_OPENAI_FAILURES_MAX", "0")]);
        assert_eq!(r.code, 0, "{r:?}");
        let events = run_events(&lake, "s");
        (lake, events)
    };
    let reference = Stub::start(|_, body| by_content(body));
    let (_, want) = run(&reference, "serial-ref", "1");
    let want = answered_structure(&want, &format!("openai:{}#stub-model", reference.base_url()));
    // 40 ms a request, one at a time, and a timeout of 0.5 s: 16 requests
    // queued at once would wait up to 0.64 s, so a fixed limit of 16 times
    // out and resends what the server is still working on.
    let serial = Stub::start_serial(|_, body| Reply::Delay(Duration::from_millis(40), Box::new(by_content(body))));
    let (lake, events) = run(&serial, "serial-16", "16");
    let spec = format!("openai:{}#stub-model", serial.base_url());
    same_events(&answered_structure(&events, &spec), &want);
    let calls = events.iter().filter(|e| matches!(e, Event::ModelCall(_))).count();
    assert_eq!(serial.received().len(), calls, "one request per call: nothing timed out, nothing was resent");
    no_copy_while_served(&serial);
    let r = magma(&["replay", "verify", "--lake", lake.to_str().unwrap(), "--run", "s"]);
    assert_eq!(r.code, 0, "{r:?}");
    // The same server with one request (the 6th to arrive) taking 0.8 s:
    // it times out, and whatever else times out behind it, yet no copy
    // reaches the server while it still serves the first, and every request
    // it got is an attempt in the log.
    let slow = Stub::start_serial(|i, body| {
        let ms = if i == 5 { 800 } else { 40 };
        Reply::Delay(Duration::from_millis(ms), Box::new(by_content(body)))
    });
    let (_, events) = run(&slow, "serial-slow", "16");
    same_events(&answered_structure(&events, &format!("openai:{}#stub-model", slow.base_url())), &want);
    let calls = events.iter().filter(|e| matches!(e, Event::ModelCall(_))).count();
    assert_eq!(slow.received().len(), attempts(&events));
    assert!(attempts(&events) > calls, "the slow request timed out and was sent again");
    no_copy_while_served(&slow);
}

#[test]
fn a_server_that_hangs_in_a_pool_of_two_costs_no_answer() {
    let args = |l: &str, spec: &str| -> Vec<String> {
        let a = ["gen", "--lake", l, "--run", "h", "--collector", "rollout", "--tasks", "16", "--concurrency", "4"];
        let mut a: Vec<String> = a.iter().map(|s| s.to_string()).collect();
        a.extend(["--policy".to_string(), spec.to_string()]);
        a
    };
    let run = |a: &[String]| magma_env(&a.iter().map(String::as_str).collect::<Vec<_>>(), &[]);
    let reference = Stub::start(|_, body| by_content(body));
    let r0 = scratch("hang-ref");
    let reference_spec = format!("openai:{}#stub-model", reference.base_url());
    assert_eq!(run(&args(r0.to_str().unwrap(), &reference_spec)).code, 0);
    // B takes every connection and answers nothing within the timeout.
    let a = Stub::start(|_, body| by_content(body));
    let b = Stub::start(|_, _| Reply::Delay(Duration::from_secs(3), Box::new(Reply::Text("too late".into()))));
    let spec = format!("openai:{},{}#stub-model", a.base_url(), b.base_url());
    let lake = scratch("hang");
    let l = lake.to_str().unwrap();
    let r = run(&args(l, &spec));
    assert_eq!(r.code, 0, "{r:?}");
    let events = run_events(&lake, "h");
    same_events(&answered_structure(&events, &spec), &answered_structure(&run_events(&r0, "h"), &reference_spec));
    let policy = policy_calls(&events);
    assert!(policy.iter().all(|c| c.parse_error.is_none()), "every call answered");
    let mut timed_out = 0;
    for c in &policy {
        let attempts = c.request["attempts"].as_array().unwrap();
        assert_eq!(attempts.last().unwrap()["endpoint"], a.base_url().as_str());
        for f in &attempts[..attempts.len() - 1] {
            assert_eq!(f["endpoint"], b.base_url().as_str(), "only B failed: {f}");
            assert!(f["error"].as_str().unwrap().contains("timeout"), "{f}");
            timed_out += 1;
        }
    }
    assert!(timed_out >= 1, "some request met B hanging");
    assert_eq!(a.received().len() + b.received().len(), attempts(&events));
    // A timed-out call went on to A, never to B again while B held it.
    no_copy_while_served(&b);
    let r = magma(&["replay", "verify", "--lake", l, "--run", "h"]);
    assert!(r.code == 0 && r.stdout.contains("every state hash matches"), "{r:?}");
}

#[test]
fn resume_after_a_sigkill_against_a_pool_gives_the_uninterrupted_lake() {
    // Both campaigns run against the same pool, so run.json and every table
    // but model_calls (which logs latencies and who answered) are the same
    // bytes; the log is the same but for those.
    let a = Stub::start(|_, body| Reply::Delay(Duration::from_millis(3), Box::new(by_content(body))));
    let b = Stub::start(|_, body| Reply::Delay(Duration::from_millis(3), Box::new(by_content(body))));
    let spec = format!("openai:{},{}#stub-model", a.base_url(), b.base_url());
    let args = |l: &str, resume: bool| -> Vec<String> {
        let a = ["gen", "--lake", l, "--run", "r", "--collector", "magma-gen", "--tasks", "16", "--batch-tasks", "2"];
        let mut a: Vec<String> = a.iter().map(|s| s.to_string()).collect();
        a.extend(["--concurrency", "8", "--policy", &spec].map(String::from));
        if resume {
            a.push("--resume".into());
        }
        a
    };
    let timeless = |lake: &Path| -> BTreeMap<String, String> {
        digests(lake)
            .into_iter()
            .filter(|(f, _)| !f.contains("model_calls") && !f.ends_with(".mcap") && !f.contains("commits"))
            .collect()
    };
    let want_lake = scratch("kill-pool-ref");
    let r = magma(&args(want_lake.to_str().unwrap(), false).iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(r.code, 0, "{r:?}");
    let lake = scratch("kill-pool");
    let l = lake.to_str().unwrap().to_string();
    let commits = |l: &Path| {
        let names = std::fs::read_dir(l.join("runs/r/commits")).unwrap();
        names.filter(|e| !e.as_ref().unwrap().file_name().to_string_lossy().starts_with('.')).count()
    };
    let mut child = Command::new(BIN)
        .args(args(&l, false))
        .envs([("MAGMA_OPENAI_TIMEOUT_S", "0.5"), ("MAGMA_OPENAI_RETRIES", "2"), ("MAGMA_OPENAI_BACKOFF_MS", "5")])
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Killed once two batches are committed (and the run's record) and
    // others are in flight.
    let t0 = std::time::Instant::now();
    while !(lake.join("runs/r/commits").is_dir() && commits(&lake) >= 3) {
        assert!(t0.elapsed() < Duration::from_secs(120), "no commits");
        std::thread::sleep(Duration::from_millis(2));
    }
    let _ = child.kill(); // SIGKILL
    let _ = child.wait();
    assert!(commits(&lake) < commits(&want_lake), "killed before the end");
    // The files the commit records name, with their hashes.
    let committed: BTreeMap<String, String> = magma_lake::Lake::open(&lake)
        .unwrap()
        .commits("r")
        .unwrap_or_default()
        .iter()
        .flat_map(|c| c.files.iter().map(|f| (f.path.clone(), f.blake3.clone())))
        .collect();
    assert!(!committed.is_empty());
    let r = magma(&args(&l, true).iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(r.code, 0, "{r:?}");
    // Nothing committed before the kill was rewritten.
    let after = digests(&lake);
    for (f, d) in &committed {
        assert_eq!(after.get(f), Some(d), "{f} rewritten");
    }
    assert_eq!(timeless(&lake), timeless(&want_lake));
    let (got, want) = (run_events(&lake, "r"), run_events(&want_lake, "r"));
    same_events(&answered_structure(&got, &spec), &answered_structure(&want, &spec));
    for (cmd, needle) in [("check", "ok:"), ("verify", "every state hash matches")] {
        let r = match cmd {
            "check" => magma(&["lake", "check", "--lake", &l]),
            _ => magma(&["replay", "verify", "--lake", &l, "--run", "r"]),
        };
        assert!(r.code == 0 && r.stdout.contains(needle), "{r:?}");
    }
}
