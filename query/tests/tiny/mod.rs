//! A hand-built lake for the views' golden tests: events written one by one
//! through the lake writer, so the answers can be worked out by hand.

#![allow(dead_code)]

use std::path::{Path, PathBuf};

use magma_lake::Lake;
use magma_lake::batch::{BatchWriter, EventSink};
use magma_schemas::events::{
    Candidate, CandidateKind, Event, Intervention, ModelCall, Node, Origin, Role, Rollout, RolloutEdge, RunStarted,
    StageStarted, TaskStarted, Transition, log_time,
};
use magma_schemas::{Action, FORMAT_VERSION};
use serde_json::json;

pub fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("magma-query-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// One task's events, in emission order, with ids `(task << 32) | n`.
pub struct TaskBuilder {
    pub run: String,
    pub task: u32,
    events: Vec<Event>,
    depth: std::collections::BTreeMap<u64, u32>,
    stage_of: std::collections::BTreeMap<u64, u32>,
}

pub fn id(task: u32, n: u64) -> u64 {
    ((task as u64) << 32) | n
}

impl TaskBuilder {
    pub fn new(run: &str, task: u32, stages: u32) -> TaskBuilder {
        let mut b = TaskBuilder {
            run: run.into(),
            task,
            events: vec![],
            depth: Default::default(),
            stage_of: Default::default(),
        };
        b.events.push(Event::TaskStarted(TaskStarted {
            run: run.into(),
            task,
            scenario: "warehouse".into(),
            block: "tiny".into(),
            seed: task as u64,
            stages,
            spec: json!({}),
            tools: json!([]),
        }));
        b.events.push(Event::Node(Node {
            run: run.into(),
            task,
            node: id(task, 0),
            parent: None,
            stage: 0,
            depth: 0,
            state_hash: "h0".into(),
            origin: Origin::Root,
        }));
        b.depth.insert(id(task, 0), 0);
        b.stage_of.insert(id(task, 0), 0);
        b.stage_started(0, 0);
        b
    }

    pub fn stage_started(&mut self, stage: u32, node: u64) {
        self.events.push(Event::StageStarted(StageStarted {
            run: self.run.clone(),
            task: self.task,
            stage,
            node: id(self.task, node),
            stage_seed: 0,
            steps_min: 1,
            steps_budget: 4,
            instruction: format!("stage {stage}"),
            perturbations: json!([]),
        }));
    }

    /// Node `child` reached from `node` by `action`, step `step` of the
    /// parent's stage; `closed` is the stage verdict when the step closed it.
    pub fn step(&mut self, node: u64, child: u64, step: u32, action: Action, origin: Origin, closed: Option<bool>) {
        let (node, child) = (id(self.task, node), id(self.task, child));
        let stage = self.stage_of[&node];
        let depth = self.depth[&node] + 1;
        let child_stage = if closed == Some(true) { stage + 1 } else { stage };
        self.depth.insert(child, depth);
        self.stage_of.insert(child, child_stage);
        self.events.push(Event::Node(Node {
            run: self.run.clone(),
            task: self.task,
            node: child,
            parent: Some(node),
            stage: child_stage,
            depth,
            state_hash: format!("h{child}"),
            origin,
        }));
        self.events.push(Event::Transition(Transition {
            run: self.run.clone(),
            task: self.task,
            node,
            child,
            stage,
            step,
            raw: action.render(),
            tool_call: action.tool_call().cloned(),
            action,
            feedback: None,
            child_hash: format!("h{child}"),
            valid: true,
            failure_class: None,
            stage_closed: closed.is_some(),
            stage_success: closed,
            stage_failure: None,
            model_call: None,
        }));
    }

    pub fn call(&mut self, call: u64, node: u64, role: Role, model: &str) {
        self.events.push(Event::ModelCall(ModelCall {
            run: self.run.clone(),
            task: self.task,
            call: id(self.task, call),
            node: id(self.task, node),
            role,
            model: model.into(),
            messages: vec![],
            request: json!({}),
            response: String::new(),
            parsed: None,
            parse_error: None,
            latency_ms: 0.0,
            prompt_tokens: Some(10),
            completion_tokens: Some(2),
        }));
    }

    /// A rollout of `stage` along the nodes of `path` (first = stage root).
    pub fn rollout(&mut self, rollout: u64, stage: u32, path: &[u64], success: bool) {
        let r = id(self.task, rollout);
        self.events.push(Event::Rollout(Rollout {
            run: self.run.clone(),
            task: self.task,
            rollout: r,
            root: id(self.task, path[0]),
            leaf: id(self.task, *path.last().unwrap()),
            stage,
            success,
            failure_class: None,
            steps: path.len() as u32 - 1,
        }));
        for w in path.windows(2) {
            self.events.push(Event::RolloutEdge(RolloutEdge {
                run: self.run.clone(),
                task: self.task,
                rollout: r,
                node: id(self.task, w[0]),
                child: id(self.task, w[1]),
                stage,
            }));
        }
    }

    /// An intervention at failed `leaf` with `(kind, node, child)` candidates.
    pub fn intervention(
        &mut self,
        intervention: u64,
        leaf: u64,
        stage: u32,
        step: u32,
        candidates: &[(CandidateKind, u64, Option<u64>, Action)],
    ) {
        self.events.push(Event::Intervention(Intervention {
            run: self.run.clone(),
            task: self.task,
            intervention: id(self.task, intervention),
            leaf: id(self.task, leaf),
            stage,
            failure_class: None,
            diagnosed_step: step,
            diagnosis: "hand-made".into(),
            candidates: candidates
                .iter()
                .map(|(kind, node, child, action)| Candidate {
                    kind: *kind,
                    node: id(self.task, *node),
                    action: action.clone(),
                    child: child.map(|c| id(self.task, c)),
                })
                .collect(),
            model_calls: vec![],
        }));
    }
}

/// Writes a run: its run batch, then one batch of `tasks`.
pub fn write_run(lake_dir: &Path, run: &str, collector: &str, tasks: Vec<TaskBuilder>) {
    let lake = Lake::create_or_open(lake_dir).unwrap();
    lake.write_run_config(run, &json!({"run": run, "collector": collector})).unwrap();
    let mut w = BatchWriter::begin(&lake, run, "run", vec![]).unwrap();
    w.emit(
        log_time(0, 0) - 1,
        &Event::RunStarted(RunStarted {
            run: run.into(),
            format: FORMAT_VERSION,
            collector: collector.into(),
            seed: 0,
            policy: "tiny-4b".into(),
            coach: "tiny-coach".into(),
            tasks: tasks.len() as u32,
            config: json!({}),
            versions: Default::default(),
        }),
    )
    .unwrap();
    w.commit().unwrap();
    let ids: Vec<u32> = tasks.iter().map(|t| t.task).collect();
    let mut w = BatchWriter::begin(&lake, run, "batch-00000", ids).unwrap();
    for t in tasks {
        for (seq, e) in t.events.iter().enumerate() {
            w.emit(log_time(t.task, seq as u64), e).unwrap();
        }
    }
    w.commit().unwrap();
}

pub fn pick(o: &str) -> Action {
    Action::call("", "pick", json!({ "object": o }))
}
