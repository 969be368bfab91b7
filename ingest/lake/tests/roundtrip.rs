//! Every event kind survives MCAP and Parquet: written, read back, equal.
//! Also the linear recovery scan of a file whose writer died.

use std::collections::BTreeMap;

use magma_lake::mcap_log::{McapLog, read_all, read_time_range, recover};
use magma_lake::parquet_out::{TableBuilder, cells_of, read_table, write_table};
use magma_schemas::chat::{ChatMessage, action_message};
use magma_schemas::events::*;
use magma_schemas::tables::{row, schema};
use magma_schemas::{Action, FailureClass, Feedback, ToolCall};
use serde_json::json;

fn tmp(name: &str) -> std::path::PathBuf {
    let d = std::env::temp_dir().join(format!("magma-roundtrip-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d.join(name)
}

/// One event of every kind, optional fields both set and unset.
fn samples() -> Vec<Event> {
    let run = "r".to_string();
    let act = Action::call("Taking it.", "take", json!({"name": "shirt"}));
    vec![
        Event::RunStarted(RunStarted {
            run: run.clone(),
            format: 1,
            collector: "rollout".into(),
            seed: 7,
            policy: "noisy-oracle:small".into(),
            coach: "none".into(),
            tasks: 3,
            config: json!({"a": 1}),
            versions: BTreeMap::from([("mcap".into(), "0.26.0".into())]),
        }),
        Event::TaskStarted(TaskStarted {
            run: run.clone(),
            task: 2,
            scenario: "laundry".into(),
            block: "laundry".into(),
            seed: 99,
            stages: 4,
            spec: json!({"x": [1, 2]}),
            tools: json!([{"type": "function", "function": {"name": "t"}}]),
        }),
        Event::StageStarted(StageStarted {
            run: run.clone(),
            task: 2,
            stage: 1,
            node: task_scoped_id(2, 5),
            stage_seed: u64::MAX / 3,
            steps_min: 4,
            steps_budget: 6,
            instruction: "Wash the white clothes.".into(),
            perturbations: json!([{"family": "unreachable"}]),
        }),
        Event::Node(Node {
            run: run.clone(),
            task: 2,
            node: task_scoped_id(2, 0),
            parent: None,
            stage: 0,
            depth: 0,
            state_hash: "00".repeat(16),
            origin: Origin::Root,
        }),
        Event::Node(Node {
            run: run.clone(),
            task: 2,
            node: task_scoped_id(2, 1),
            parent: Some(task_scoped_id(2, 0)),
            stage: 0,
            depth: 1,
            state_hash: "ab".repeat(16),
            origin: Origin::CoachRecovery,
        }),
        Event::Transition(Transition {
            run: run.clone(),
            task: 2,
            node: task_scoped_id(2, 0),
            child: task_scoped_id(2, 1),
            stage: 0,
            step: 0,
            raw: "Taking it.\n<tool_call>...".into(),
            action: act.clone(),
            tool_call: act.tool_call().cloned(),
            feedback: Some(Feedback::failed("grasp_failed", "The grasp failed.")),
            child_hash: "ab".repeat(16),
            valid: true,
            failure_class: None,
            stage_closed: false,
            stage_success: None,
            stage_failure: None,
            model_call: Some(task_scoped_id(2, 0)),
        }),
        Event::Transition(Transition {
            run: run.clone(),
            task: 2,
            node: task_scoped_id(2, 1),
            child: task_scoped_id(2, 2),
            stage: 0,
            step: 1,
            raw: "<tool_call>{".into(),
            action: Action::Malformed { raw: "<tool_call>{".into() },
            tool_call: None,
            feedback: None,
            child_hash: "cd".repeat(16),
            valid: false,
            failure_class: Some(FailureClass::FormatFailure),
            stage_closed: true,
            stage_success: Some(false),
            stage_failure: Some(FailureClass::FormatFailure),
            model_call: None,
        }),
        Event::ChatMessage(ChatMessageLogged {
            run: run.clone(),
            task: 2,
            message: task_scoped_id(2, 0),
            node: task_scoped_id(2, 0),
            position: 0,
            chat: ChatMessage::new("user", "hi"),
        }),
        Event::ChatMessage(ChatMessageLogged {
            run: run.clone(),
            task: 2,
            message: task_scoped_id(2, 1),
            node: task_scoped_id(2, 5),
            position: 1,
            chat: action_message(
                &Action::Turn { text: "ok".into(), call: Some(ToolCall::new("t", json!({"b": 1, "a": "x"}))) },
                "raw",
                "call_0",
            ),
        }),
        Event::ModelCall(ModelCall {
            run: run.clone(),
            task: 2,
            call: task_scoped_id(2, 0),
            node: task_scoped_id(2, 0),
            role: Role::Policy,
            model: "m".into(),
            messages: vec![task_scoped_id(2, 0), task_scoped_id(2, 1)],
            request: json!({"model": "m", "n": 1}),
            response: "raw".into(),
            parsed: Some(json!({"kind": "turn"})),
            parse_error: None,
            latency_ms: 12.5,
            prompt_tokens: Some(10),
            completion_tokens: None,
        }),
        Event::Intervention(Intervention {
            run: run.clone(),
            task: 2,
            intervention: task_scoped_id(2, 0),
            leaf: task_scoped_id(2, 2),
            stage: 0,
            failure_class: Some(FailureClass::GoalFailure),
            diagnosed_step: 1,
            diagnosis: "placed after a failed grasp".into(),
            candidates: vec![Candidate {
                kind: CandidateKind::Correction,
                node: task_scoped_id(2, 1),
                action: act.clone(),
                child: None,
            }],
            model_calls: vec![1, 2],
        }),
        Event::Rollout(Rollout {
            run: run.clone(),
            task: 2,
            rollout: task_scoped_id(2, 0),
            root: task_scoped_id(2, 0),
            leaf: task_scoped_id(2, 2),
            stage: 0,
            success: false,
            failure_class: Some(FailureClass::FormatFailure),
            steps: 2,
        }),
        Event::RolloutEdge(RolloutEdge {
            run: run.clone(),
            task: 2,
            rollout: task_scoped_id(2, 0),
            node: task_scoped_id(2, 0),
            child: task_scoped_id(2, 1),
            stage: 0,
        }),
        Event::RepairStep(RepairStep {
            run,
            task: 2,
            intervention: task_scoped_id(2, 0),
            stage: 0,
            position: 1,
            node: task_scoped_id(2, 1),
            prompt: vec![magma_schemas::chat::ChatMessage::new("assistant", "grasping again")],
            raw: "raw".into(),
            action: act.clone(),
        }),
    ]
}

#[test]
fn every_kind_covered() {
    let kinds: std::collections::BTreeSet<EventKind> = samples().iter().map(Event::kind).collect();
    assert_eq!(kinds.len(), EventKind::ALL.len());
}

#[test]
fn mcap_round_trip() {
    let path = tmp("rt.mcap");
    let events = samples();
    let mut log = McapLog::create(&path).unwrap();
    for (i, e) in events.iter().enumerate() {
        log.write(log_time(2, i as u64), e).unwrap();
    }
    log.finish().unwrap();
    let back = read_all(&path).unwrap();
    assert_eq!(back.len(), events.len());
    for (i, ((t, e), orig)) in back.iter().zip(&events).enumerate() {
        assert_eq!(*t, log_time(2, i as u64));
        assert_eq!(e, orig);
    }
    let (s, end) = task_time_range(2);
    assert_eq!(read_time_range(&path, s, end).unwrap().len(), events.len());
    assert!(read_time_range(&path, task_time_range(3).0, task_time_range(3).1).unwrap().is_empty());
}

#[test]
fn parquet_round_trip() {
    for (i, e) in samples().iter().enumerate() {
        let path = tmp(&format!("rt-{i}.parquet"));
        // The writer's column builders and the cells of `row` are two sinks
        // of one `write_row`: what is read back must be the cells.
        let r = row(e, log_time(2, i as u64));
        let mut t = TableBuilder::new(e.kind());
        t.push(e, log_time(2, i as u64));
        write_table(&path, t).unwrap();
        let (sch, batches) = read_table(&path).unwrap();
        assert_eq!(sch.fields(), schema(e.kind()).fields(), "{:?}", e.kind());
        let cells: Vec<_> = batches.iter().flat_map(cells_of).collect();
        assert_eq!(cells, vec![r], "{:?}", e.kind());
    }
}

#[test]
fn unfinished_file_is_recovered_by_a_linear_scan() {
    let path = tmp("unfinished.mcap");
    let big = samples().into_iter().find(|e| e.kind() == EventKind::ModelCall).unwrap();
    let n = 2_000;
    {
        let f = std::fs::File::create(&path).unwrap();
        let mut log = McapLog::new(std::io::BufWriter::new(f)).unwrap();
        for i in 0..n {
            log.write(log_time(0, i), &big).unwrap();
        }
        // The writer dies here: no summary, no footer, the open chunk lost.
        std::mem::forget(log);
    }
    assert!(read_all(&path).is_err(), "an unfinished file must not read as whole");
    let r = recover(&path).unwrap();
    let (got, stopped) = (r.events, r.stopped);
    assert!(!got.is_empty() && got.len() < n as usize, "recovered {} of {n}", got.len());
    assert!(stopped.is_some());
    for (i, (t, e)) in got.iter().enumerate() {
        assert_eq!(*t, log_time(0, i as u64));
        assert_eq!(e, &big);
    }
}
