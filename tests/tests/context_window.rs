//! A served model's context window, against a loopback server that counts
//! a prompt's tokens its own way and refuses what does not fit, as vLLM and
//! llama.cpp do: with the window in the spec (`#model?ctx=N`), from
//! `/v1/models`, or learned from the refusal itself. Every request stays
//! inside the window; each call logs what it left out; the logged chat with
//! that shortening applied is byte for byte the chat that was sent; the SFT
//! export's prompts are the ones sent, at shortened states too (each the
//! message list the server received), and `export verify` agrees; the
//! requests do not depend on `--concurrency`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use magma_models::context::{TOOL_OUTPUT_KEEP, fit};
use magma_models::openai::Endpoint;
use magma_models::openai_stub::{Received, Reply, Stub};
use magma_schemas::chat::ChatMessage;
use magma_schemas::context::{Shortening, shorten_text};
use magma_schemas::events::{Event, ModelCall, Role};
use magma_tests::{Run, run_events};
use serde_json::{Value, json};

const BIN: &str = env!("CARGO_BIN_EXE_magma");
const MAX_TOKENS: u32 = 64;

fn scratch(name: &str) -> PathBuf {
    magma_tests::scratch("context_window", name)
}

fn magma(args: &[&str]) -> Run {
    let max_tokens = MAX_TOKENS.to_string();
    let env = [
        ("MAGMA_OPENAI_TIMEOUT_S", "5"),
        ("MAGMA_OPENAI_RETRIES", "1"),
        ("MAGMA_OPENAI_BACKOFF_MS", "5"),
        ("MAGMA_OPENAI_MAX_TOKENS", max_tokens.as_str()),
    ];
    magma_tests::run_env(BIN, args, &env)
}

/// The server's token count of a request: its messages and tools at
/// `bytes_per_token`.
fn tokens(body: &Value, bytes_per_token: usize) -> usize {
    let text = format!("{}{}", body["messages"], body.get("tools").unwrap_or(&Value::Null));
    text.len().div_ceil(bytes_per_token)
}

#[derive(Clone, Copy)]
enum Wording {
    LlamaCpp,
    Vllm,
}

/// What the expert did next, by (the task's first instruction, the last
/// message before its turn), in order: the policy stub plays the expert,
/// so tasks succeed and their states are selected for export. The newest
/// message of a prompt is never shortened, so the key survives fitting; a
/// state the expert met again takes its next turn there (counted among
/// the messages the prompt still holds).
type Script = BTreeMap<(String, String), Vec<Value>>;

fn expert_script(events: &[Event]) -> Script {
    let mut chats: BTreeMap<u32, BTreeMap<u32, &ChatMessage>> = BTreeMap::new();
    for e in events {
        if let Event::ChatMessage(m) = e {
            chats.entry(m.task).or_default().insert(m.position, &m.chat);
        }
    }
    let mut script = Script::new();
    for chat in chats.values() {
        let chat: Vec<&ChatMessage> = chat.values().copied().collect();
        for (i, m) in chat.iter().enumerate().skip(2) {
            if m.role == "assistant" {
                let key = (chat[1].content.clone(), chat[i - 1].content.clone());
                let calls: Vec<Value> = m
                    .tool_calls
                    .iter()
                    .map(|c| {
                        json!({"id": "c", "type": "function",
                        "function": {"name": c.function.name, "arguments": c.function.arguments}})
                    })
                    .collect();
                let mut turn = json!({"role": "assistant", "content": m.content});
                if !calls.is_empty() {
                    turn["tool_calls"] = json!(calls);
                }
                script.entry(key).or_default().push(turn);
            }
        }
    }
    script
}

/// A model server with a window of `window` tokens that counts
/// `bytes_per_token`: a prompt that does not leave room for `max_tokens`
/// is refused as its kind of server words it; else the expert's next call
/// where `script` knows it (the first tool with "x" arguments otherwise),
/// or a coach answer, with the count in `usage`.
fn server(window: usize, bytes_per_token: usize, wording: Wording) -> Stub {
    scripted(window, bytes_per_token, wording, Script::new())
}

fn scripted(window: usize, bytes_per_token: usize, wording: Wording, script: Script) -> Stub {
    Stub::start(move |_, body| {
        let n = tokens(body, bytes_per_token);
        let max = body["max_tokens"].as_u64().unwrap_or(0) as usize;
        if n + max > window {
            let msg = match wording {
                Wording::LlamaCpp => json!({"error": {"code": 400, "type": "exceed_context_size_error",
                    "message": format!("the request exceeds the available context size ({window} tokens)"),
                    "n_prompt_tokens": n, "n_ctx": window}}),
                Wording::Vllm => json!({"object": "error", "type": "BadRequestError", "code": 400,
                    "message": format!("This model's maximum context length is {window} tokens. However, you requested {} tokens ({n} in the messages, {max} in the completion).", n + max)}),
            };
            return Reply::Status(400, msg.to_string());
        }
        let msgs = body["messages"].as_array().cloned().unwrap_or_default();
        let text = |v: Option<&Value>| v.and_then(|m| m["content"].as_str()).unwrap_or("").to_string();
        let last = text(msgs.last());
        let cut = shorten_text(&last, TOOL_OUTPUT_KEEP);
        let prefix = cut.split(" [... ").next().unwrap_or("").to_string();
        let seen = msgs[..msgs.len().saturating_sub(1)]
            .iter()
            .filter(|m| {
                m["content"]
                    .as_str()
                    .is_some_and(|c| c == last || (c.starts_with(&prefix) && c.ends_with("context window]")))
            })
            .count();
        let turn = script.get(&(text(msgs.get(1)), last)).map(|turns| &turns[seen.min(turns.len() - 1)]);
        let message = match (body.get("tools"), turn) {
            (Some(_), Some(turn)) => turn.clone(),
            (Some(tools), None) => {
                let tool = &tools[0]["function"];
                let mut args = serde_json::Map::new();
                for r in tool["parameters"]["required"].as_array().into_iter().flatten() {
                    args.insert(r.as_str().unwrap().into(), json!("x"));
                }
                json!({"role": "assistant", "content": "", "tool_calls": [{"id": "c", "type": "function",
                    "function": {"name": tool["name"], "arguments": Value::Object(args).to_string()}}]})
            }
            (None, _) => json!({"role": "assistant",
                "content": "{\"step\": 0, \"diagnosis\": \"the first step\", \"correction\": null, \"recovery\": null}"}),
        };
        Reply::Raw(
            json!({"choices": [{"index": 0, "message": message, "finish_reason": "stop"}],
                   "usage": {"prompt_tokens": n, "completion_tokens": 5}})
            .to_string(),
        )
    })
}

fn calls(events: &[Event]) -> Vec<&ModelCall> {
    events
        .iter()
        .filter_map(|e| match e {
            Event::ModelCall(m) => Some(m),
            _ => None,
        })
        .collect()
}

fn chat_of(events: &[Event], call: &ModelCall) -> Vec<ChatMessage> {
    let by_id: BTreeMap<(u32, u64), &ChatMessage> = events
        .iter()
        .filter_map(|e| match e {
            Event::ChatMessage(m) => Some(((m.task, m.message), &m.chat)),
            _ => None,
        })
        .collect();
    call.messages.iter().map(|id| by_id[&(call.task, *id)].clone()).collect()
}

fn collect(lake: &Path, run: &str, spec: &str, concurrency: &str) {
    let l = lake.to_str().unwrap();
    let r = magma(&[
        "gen",
        "--lake",
        l,
        "--run",
        run,
        "--collector",
        "magma-gen",
        "--tasks",
        "6",
        "--policy",
        spec,
        "--coach",
        spec,
        "--concurrency",
        concurrency,
    ]);
    assert_eq!(r.code, 0, "{r:?}");
}

/// Each policy call's chat, shortened as it logged, is the chat it sent
/// (the system message aside: the request's is the policy prompt); the
/// count of how many calls left something out.
fn every_policy_call_sent_its_logged_shortening(events: &[Event]) -> usize {
    let mut shortened = 0;
    for c in calls(events).into_iter().filter(|c| c.role == Role::Policy) {
        let s = Shortening::of_request(&c.request).unwrap();
        shortened += usize::from(!s.is_empty());
        let chat = s.apply(&chat_of(events, c)).unwrap();
        let sent: Vec<ChatMessage> = serde_json::from_value(c.request["body"]["messages"].clone()).unwrap();
        assert_eq!(sent.len(), chat.len(), "call {}", c.call);
        assert_eq!(&sent[1..], &chat[1..], "call {}", c.call);
    }
    shortened
}

/// The window the run's longest request would need, at 4 bytes a token.
fn longest_prompt(events: &[Event]) -> usize {
    calls(events).iter().filter(|c| c.role == Role::Policy).map(|c| tokens(&c.request["body"], 4)).max().unwrap()
}

fn export_and_verify(lake: &Path, run: &str) -> Vec<Value> {
    let (out, rows) = export_rows(lake, run);
    verify_export(lake, run, &out);
    rows
}

/// `export sft` of `run` as JSON lines: the dataset's folder and its rows.
fn export_rows(lake: &Path, run: &str) -> (PathBuf, Vec<Value>) {
    let out = lake.with_extension(format!("{run}.sft"));
    let _ = std::fs::remove_dir_all(&out);
    let (l, o) = (lake.to_str().unwrap(), out.to_str().unwrap());
    let r = magma(&["export", "sft", "--lake", l, "--run", run, "--out", o, "--format", "jsonl"]);
    assert_eq!(r.code, 0, "{r:?}");
    let bytes = std::fs::read(out.join("data/train-00000-of-00001.jsonl.zst")).unwrap();
    let text = String::from_utf8(zstd::decode_all(&bytes[..]).unwrap()).unwrap();
    (out, text.lines().map(|l| serde_json::from_str(l).unwrap()).collect())
}

/// `export verify` of the dataset at `out` and `replay verify` of `run`
/// pass; the dataset is removed.
fn verify_export(lake: &Path, run: &str, out: &Path) {
    let (l, o) = (lake.to_str().unwrap(), out.to_str().unwrap());
    let r = magma(&["export", "verify", "--lake", l, "--dataset", o]);
    assert_eq!(r.code, 0, "{r:?}");
    let r = magma(&["replay", "verify", "--lake", l, "--run", run]);
    assert_eq!(r.code, 0, "{r:?}");
    let _ = std::fs::remove_dir_all(out);
}

#[test]
fn a_growing_history_is_fitted_to_the_window_and_exported_as_sent() {
    // A policy that plays the expert where the expert was (so tasks
    // succeed and deep states are exported) and the first tool anywhere
    // else (so one task fails and the coach is asked).
    let lake = scratch("fitted");
    let l = lake.to_str().unwrap();
    let r = magma(&["gen", "--lake", l, "--run", "expert", "--collector", "expert", "--tasks", "6"]);
    assert_eq!(r.code, 0, "{r:?}");
    let mut script = expert_script(&run_events(&lake, "expert"));
    let slip = script.keys().find(|(first, last)| first == last).cloned().unwrap();
    script.remove(&slip);

    // The run with room for everything: how long its prompts grow.
    let roomy = scripted(1 << 20, 4, Wording::LlamaCpp, script.clone());
    collect(&lake, "whole", &format!("openai:{}#m", roomy.base_url()), "1");
    let events = run_events(&lake, "whole");
    assert_eq!(every_policy_call_sent_its_logged_shortening(&events), 0);
    assert!(calls(&events).iter().all(|c| c.request.get("context").is_none()), "no window, no context logged");
    let longest = longest_prompt(&events);

    // A window a fifth short of the longest prompt.
    let window = longest * 4 / 5 + MAX_TOKENS as usize;
    let tight = scripted(window, 4, Wording::LlamaCpp, script);
    let spec = format!("openai:{}#m?ctx={window}", tight.base_url());
    collect(&lake, "fitted", &spec, "1");
    let events = run_events(&lake, "fitted");
    let shortened = every_policy_call_sent_its_logged_shortening(&events);
    assert!(shortened > 0, "a window {window} below the longest prompt {longest} shortens some");
    for c in calls(&events).into_iter().filter(|c| c.role == Role::Policy) {
        let ctx = &c.request["context"];
        assert_eq!(ctx["window"], json!(window), "call {}", c.call);
        // The estimate fits, or the rule left out all it may (the
        // estimate errs long before the task's first answer, so such a
        // prompt may still fit the server's count).
        let fits = ctx["estimate"].as_u64().unwrap() <= ctx["budget"].as_u64().unwrap();
        assert_eq!(ctx["fits"], json!(fits));
        let all = fit(&chat_of(&events, c), |_| false);
        assert!(fits || Shortening::of_request(&c.request).unwrap() == all, "call {}: {ctx}", c.call);
        let last = c.request["attempts"].as_array().unwrap().last().unwrap().clone();
        assert_eq!(last["status"], json!(200), "call {} was refused: {last}", c.call);
        assert!(tokens(&c.request["body"], 4) + MAX_TOKENS as usize <= window, "call {}", c.call);
    }
    // The coach's correction prompt shows the chat: fitted by the same rule.
    let coach: Vec<&ModelCall> =
        calls(&events).into_iter().filter(|c| matches!(c.role, Role::CoachDiagnosis | Role::CoachCorrection)).collect();
    assert!(coach.iter().any(|c| c.role == Role::CoachCorrection));
    assert!(coach.iter().all(|c| c.request["context"]["window"] == json!(window)));

    // The export's prompts are the chats sent, and `export verify` agrees.
    let rows = export_and_verify(&lake, "fitted");
    let by_call: BTreeMap<u64, &ModelCall> = calls(&events).into_iter().map(|c| (c.call, c)).collect();
    let mut checked = 0;
    for row in &rows {
        let Some(call) = row["prompt_call"].as_u64() else { continue };
        let sent = by_call[&call].request["body"]["messages"].as_array().unwrap();
        let prompt = row["prompt"].as_array().unwrap();
        assert_eq!(prompt.len(), sent.len(), "call {call}");
        for (p, s) in prompt.iter().zip(sent).skip(1) {
            assert_eq!(p["content"], s["content"], "call {call}");
        }
        checked += usize::from(!Shortening::of_request(&by_call[&call].request).unwrap().is_empty());
    }
    // Few states of these short tasks are selected, and none deep enough
    // to be shortened, so the rows checked here are whole: rows at
    // shortened states are checked in
    // `an_exported_row_at_a_shortened_state_is_the_prompt_the_server_received`.
    eprintln!("{checked} of {} exported rows have a shortened prompt", rows.len());

    // The requests are the same whatever the concurrency.
    collect(&lake, "fitted8", &spec, "8");
    let again = run_events(&lake, "fitted8");
    let bodies = |e: &[Event]| -> Vec<(u32, u64, Value)> {
        calls(e).iter().map(|c| (c.task, c.call, c.request["body"].clone())).collect()
    };
    assert_eq!(bodies(&events), bodies(&again));
}

#[test]
fn a_refusal_for_length_is_refitted_at_the_count_and_window_the_server_gives() {
    // A server that counts 2 bytes a token (more tokens than the collector
    // assumes) and names its window only when it refuses, as vLLM words it.
    let roomy = server(1 << 20, 4, Wording::Vllm);
    let lake = scratch("refused");
    collect(&lake, "whole", &format!("openai:{}#m", roomy.base_url()), "1");
    let longest = longest_prompt(&run_events(&lake, "whole")) * 2;
    let window = longest * 7 / 10 + MAX_TOKENS as usize;
    let stub = server(window, 2, Wording::Vllm);
    collect(&lake, "refit", &format!("openai:{}#m", stub.base_url()), "1");
    let events = run_events(&lake, "refit");
    let policy: Vec<&ModelCall> = calls(&events).into_iter().filter(|c| c.role == Role::Policy).collect();
    let refitted: Vec<&&ModelCall> = policy.iter().filter(|c| c.request["context"].get("refused").is_some()).collect();
    assert!(!refitted.is_empty(), "some requests were refused and sent again");
    for c in &refitted {
        let refused = &c.request["context"]["refused"];
        assert_eq!(refused["window"], json!(window));
        assert!(refused["prompt_tokens"].as_u64().unwrap() as usize + MAX_TOKENS as usize > window);
        assert_eq!(refused["attempts"][0]["status"], json!(400), "{refused}");
        let last = c.request["attempts"].as_array().unwrap().last().unwrap().clone();
        assert_eq!(last["status"], json!(200), "call {}: the refit fits: {}", c.call, c.request["context"]);
    }
    every_policy_call_sent_its_logged_shortening(&events);
    export_and_verify(&lake, "refit");
}

#[test]
fn the_window_is_taken_from_the_servers_model_listing() {
    let stub = server(100_000, 4, Wording::LlamaCpp);
    stub.set_models(json!({"object": "list", "data": [{"id": "m", "max_model_len": 100_000}]}).to_string());
    let lake = scratch("listed");
    collect(&lake, "listed", &format!("openai:{}#m", stub.base_url()), "1");
    let events = run_events(&lake, "listed");
    assert!(calls(&events).iter().all(|c| c.request["context"]["window"] == json!(100_000)));
    // The listing is not a chat request: the stub neither counted nor
    // recorded it.
    assert_eq!(
        stub.received().len(),
        calls(&events).iter().map(|c| c.request["attempts"].as_array().unwrap().len()).sum::<usize>()
    );
}

#[test]
fn a_bad_window_in_the_spec_is_a_one_line_error() {
    for (spec, needle) in [
        ("openai:http://127.0.0.1:9/v1#m?ctx=abc", "ctx= takes the context window"),
        ("openai:http://127.0.0.1:9/v1#m?ctx=10", "at least 64"),
        ("openai:http://127.0.0.1:9/v1#m?temperature=1", "the only option after ? is ctx="),
    ] {
        assert!(Endpoint::parse(spec).unwrap_err().to_string().contains(needle), "{spec}");
        let lake = scratch("bad-spec");
        let r = magma(&[
            "gen",
            "--lake",
            lake.to_str().unwrap(),
            "--run",
            "x",
            "--collector",
            "rollout",
            "--tasks",
            "1",
            "--policy",
            spec,
        ]);
        magma_tests::assert_one_line_error(&r, needle);
        assert_eq!(r.code, 2, "{r:?}");
    }
    let ep = Endpoint::parse("openai:http://a:8000/v1,http://b:8000/v1#Qwen/Qwen3-4B?ctx=32768").unwrap();
    assert_eq!(ep.model, "Qwen/Qwen3-4B");
    assert_eq!(ep.ctx, Some(32768));
    assert_eq!(ep.name(), "openai:http://a:8000/v1,http://b:8000/v1#Qwen/Qwen3-4B?ctx=32768");
}

/// A plan of one task whose expert trajectory is 14 steps deep, every one
/// of them on a stage that succeeds (sorting at seed 10: stages of 1, 1
/// and 12 steps), so every state of a policy that plays it is selected,
/// the deep ones too.
const DEEP_PLAN: &str =
    "name = \"deep\"\n\n[[block]]\nname = \"sorting\"\nscenario = \"sorting\"\ntasks = 1\nsteps_cap = 12\n";
const DEEP_SEED: &str = "10";

/// The SFT rows of states whose policy request was shortened: each row's
/// prompt is, message for message, the list the server received for the
/// state's call, not the whole logged chat; `export verify` agrees.
#[test]
fn an_exported_row_at_a_shortened_state_is_the_prompt_the_server_received() {
    let lake = scratch("deep");
    let l = lake.to_str().unwrap();
    let plan = lake.with_extension("plan.toml");
    std::fs::write(&plan, DEEP_PLAN).unwrap();
    let p = plan.to_str().unwrap();
    let collect = |run: &str, more: &[&str]| {
        let mut args = vec!["gen", "--lake", l, "--run", run, "--plan", p, "--seed", DEEP_SEED];
        args.extend(more);
        let r = magma(&args);
        assert_eq!(r.code, 0, "{r:?}");
    };
    collect("expert", &["--collector", "expert"]);
    let script = expert_script(&run_events(&lake, "expert"));

    let roomy = scripted(1 << 20, 4, Wording::LlamaCpp, script.clone());
    collect("whole", &["--collector", "rollout", "--policy", &format!("openai:{}#m", roomy.base_url())]);
    let whole = run_events(&lake, "whole");
    assert_eq!(every_policy_call_sent_its_logged_shortening(&whole), 0);

    // A window a quarter short of the longest prompt: shortening starts
    // past the middle of the trajectory, and the deepest state, its older
    // tool outputs cut and its oldest steps dropped, still fits (at half
    // the longest, the user turns and the last steps alone do not).
    let window = longest_prompt(&whole) * 3 / 4 + MAX_TOKENS as usize;
    let tight = scripted(window, 4, Wording::LlamaCpp, script);
    collect("tight", &["--collector", "rollout", "--policy", &format!("openai:{}#m?ctx={window}", tight.base_url())]);
    let events = run_events(&lake, "tight");
    let shortened_calls = every_policy_call_sent_its_logged_shortening(&events);
    let received = tight.received();
    assert!(received.iter().all(|r| tokens(&r.body, 4) + MAX_TOKENS as usize <= window), "every request fits");
    assert_eq!(calls(&events).len(), calls(&whole).len(), "the shortened run plays the same steps");

    let (out, rows) = export_rows(&lake, "tight");
    assert_eq!(rows.len(), calls(&whole).len(), "every state of the plan's trajectory is selected");
    let by_call: BTreeMap<u64, &ModelCall> = calls(&events).into_iter().map(|c| (c.call, c)).collect();
    let mut shortened = 0;
    for row in &rows {
        let call = by_call[&row["prompt_call"].as_u64().expect("every state here has its policy call")];
        // The one request the server received for this call (the body the
        // call logged), and the messages in it.
        let sent: Vec<&Received> = received.iter().filter(|r| r.body == call.request["body"]).collect();
        assert_eq!(sent.len(), 1, "call {}: the server received its body once", call.call);
        let sent: Vec<ChatMessage> = serde_json::from_value(sent[0].body["messages"].clone()).unwrap();
        let prompt: Vec<ChatMessage> = serde_json::from_value(row["prompt"].clone()).unwrap();
        // Every message, the system message too (the served policy's
        // prompt renders the chat's rules and tools as they are).
        assert_eq!(prompt, sent, "call {}: the row's prompt is the message list the server received", call.call);
        if !Shortening::of_request(&call.request).unwrap().is_empty() {
            shortened += 1;
            let logged = chat_of(&events, call);
            assert_ne!(sent, logged, "call {}: the server got less than the whole chat", call.call);
        }
    }
    eprintln!(
        "{shortened} of {} exported rows are at a shortened state ({shortened_calls} of {} policy calls shortened)",
        rows.len(),
        calls(&events).len()
    );
    assert!(shortened > 0, "some exported row is at a shortened state");
    assert_eq!(shortened, shortened_calls, "every shortened call's state is exported");
    verify_export(&lake, "tight", &out);
    let _ = std::fs::remove_file(&plan);
}
