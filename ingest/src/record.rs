//! The per-task recorder: assigns the deterministic clock and ids in the
//! order the task's collector emits, and forwards events to a sink.

use magma_schemas::events::{Event, log_time, task_scoped_id};

use crate::batch::EventSink;
use crate::error::Result;

pub struct Recorder<'s> {
    pub run: String,
    pub task: u32,
    seq: u64,
    nodes: u32,
    calls: u32,
    rollouts: u32,
    interventions: u32,
    sink: &'s mut dyn EventSink,
}

impl<'s> Recorder<'s> {
    pub fn new(run: &str, task: u32, sink: &'s mut dyn EventSink) -> Recorder<'s> {
        Recorder { run: run.to_string(), task, seq: 0, nodes: 0, calls: 0, rollouts: 0, interventions: 0, sink }
    }

    pub fn emit(&mut self, event: Event) -> Result<()> {
        let t = log_time(self.task, self.seq);
        self.seq += 1;
        self.sink.emit(t, &event)
    }

    pub fn next_node(&mut self) -> u64 {
        self.nodes += 1;
        task_scoped_id(self.task, self.nodes - 1)
    }

    pub fn next_call(&mut self) -> u64 {
        self.calls += 1;
        task_scoped_id(self.task, self.calls - 1)
    }

    pub fn next_rollout(&mut self) -> u64 {
        self.rollouts += 1;
        task_scoped_id(self.task, self.rollouts - 1)
    }

    pub fn next_intervention(&mut self) -> u64 {
        self.interventions += 1;
        task_scoped_id(self.task, self.interventions - 1)
    }
}
