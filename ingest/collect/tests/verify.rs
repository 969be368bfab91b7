//! `replay verify` against the log: a lake as written verifies; a logged
//! state hash or chat message that replay does not reproduce is reported at
//! its node (and the chat position).

use std::sync::Arc;

use magma_collect::collect::TaskRun;
use magma_collect::magma_gen::collect_magma_gen;
use magma_collect::plan::Plan;
use magma_lake::batch::{BatchWriter, EventSink, VecSink};
use magma_lake::lake::Lake;
use magma_lake::lake_replay::verify;
use magma_lake::record::Recorder;
use magma_models::coach::OracleCoach;
use magma_models::models::parse_policy;
use magma_replay::Data;
use magma_schemas::events::Event;

const SEED: u64 = 4;

/// magma-gen's events over seven round-robin tasks (B = 2), in log order.
fn events() -> Vec<(u64, Event)> {
    let policy = parse_policy("noisy-oracle:small").unwrap();
    let mut sink = VecSink::default();
    for t in Plan::round_robin(7).tasks() {
        let spec = Arc::new(t.spec(SEED, true, Data::embedded()).unwrap());
        let mut rec = Recorder::new("r", t.index, &mut sink);
        let mut tr = TaskRun::new(&mut rec, spec, SEED, policy.as_ref());
        collect_magma_gen(&mut tr, &t, 2, Some(&OracleCoach::default())).unwrap();
    }
    sink.0
}

/// A fresh lake `name` holding `events` as run `r`, one committed batch.
fn lake(name: &str, events: &[(u64, Event)]) -> Lake {
    let root = std::env::temp_dir().join(format!("magma-verify-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let lake = Lake::create_or_open(&root).unwrap();
    lake.write_run_config("r", &serde_json::json!({ "seed": SEED })).unwrap();
    let mut w = BatchWriter::begin(&lake, "r", "batch-000000", (0..7).collect()).unwrap();
    for (t, e) in events {
        w.emit(*t, e).unwrap();
    }
    w.commit().unwrap();
    lake
}

#[test]
fn verify_replays_every_hash_and_chat_message_and_names_the_first_that_differs() {
    let events = events();
    let v = verify(&lake("as-written", &events), "r").unwrap();
    assert_eq!((v.mismatch.clone(), v.chat_mismatch), (None, None));
    assert_eq!(v.tasks, 7);
    let logged = events.iter().filter(|(_, e)| matches!(e, Event::ChatMessage(_))).count() as u64;
    assert_eq!(v.messages, logged);
    assert!(logged > 100, "{logged}");

    // A tool turn whose text is not what the tool answered.
    let mut chat = events.clone();
    let (node, position) = chat
        .iter_mut()
        .find_map(|(_, e)| match e {
            Event::ChatMessage(m) if m.chat.role == "tool" && m.position > 5 => {
                m.chat.content.push_str(" (edited)");
                Some((m.node, m.position))
            }
            _ => None,
        })
        .unwrap();
    let v = verify(&lake("chat", &chat), "r").unwrap();
    assert_eq!(v.mismatch, None);
    assert_eq!(v.chat_mismatch, Some((node, position)));

    // A missing message is a difference too, at its position.
    let mut gone = events.clone();
    let at = gone.iter().position(|(_, e)| matches!(e, Event::ChatMessage(m) if m.position == 3)).unwrap();
    let Event::ChatMessage(m) = gone.remove(at).1 else { unreachable!() };
    assert_eq!(verify(&lake("gone", &gone), "r").unwrap().chat_mismatch, Some((m.node, 3)));

    // A state hash that replay does not reproduce.
    let mut hash = events.clone();
    let node = hash
        .iter_mut()
        .find_map(|(_, e)| match e {
            Event::Node(n) if n.depth == 4 => {
                n.state_hash = "00".repeat(32);
                Some(n.node)
            }
            _ => None,
        })
        .unwrap();
    let v = verify(&lake("hash", &hash), "r").unwrap();
    assert_eq!(v.mismatch.map(|m| m.0), Some(node));
}
