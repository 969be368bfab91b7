//! The per-task recorder: assigns the deterministic clock and ids in the
//! order the task's collector emits, and forwards events to a sink.

use magma_schemas::events::{EVENT_TICK_NS, Event, log_time, task_scoped_id};

use crate::batch::EventSink;
use crate::error::Result;

/// How much of a task's clock and id sequences the logged events use: each
/// field is one past the largest logged sequence number.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Used {
    pub seq: u64,
    pub nodes: u32,
    pub calls: u32,
    pub messages: u32,
    pub rollouts: u32,
    pub interventions: u32,
}

impl Used {
    /// What the events of `task` use.
    pub fn of(task: u32, events: &[(u64, Event)]) -> Used {
        let seq = |id: u64| (id & 0xffff_ffff) as u32 + 1;
        let mut u = Used::default();
        for (t, e) in events {
            u.seq = u.seq.max((t - log_time(task, 0)) / EVENT_TICK_NS + 1);
            match e {
                Event::Node(n) => u.nodes = u.nodes.max(seq(n.node)),
                Event::ModelCall(m) => u.calls = u.calls.max(seq(m.call)),
                Event::ChatMessage(m) => u.messages = u.messages.max(seq(m.message)),
                Event::Rollout(r) => u.rollouts = u.rollouts.max(seq(r.rollout)),
                Event::Intervention(i) => u.interventions = u.interventions.max(seq(i.intervention)),
                _ => {}
            }
        }
        u
    }
}

pub struct Recorder<'s> {
    pub run: String,
    pub task: u32,
    seq: u64,
    nodes: u32,
    calls: u32,
    messages: u32,
    rollouts: u32,
    interventions: u32,
    sink: &'s mut dyn EventSink,
}

impl<'s> Recorder<'s> {
    pub fn new(run: &str, task: u32, sink: &'s mut dyn EventSink) -> Recorder<'s> {
        Recorder {
            run: run.to_string(),
            task,
            seq: 0,
            nodes: 0,
            calls: 0,
            messages: 0,
            rollouts: 0,
            interventions: 0,
            sink,
        }
    }

    /// A recorder that continues a task already in the lake (`gen --extend`):
    /// the clock and every id sequence start after what `last` has used, so
    /// nothing collides with the task's logged events.
    pub fn continuing(run: &str, task: u32, last: Used, sink: &'s mut dyn EventSink) -> Recorder<'s> {
        Recorder {
            run: run.to_string(),
            task,
            seq: last.seq,
            nodes: last.nodes,
            calls: last.calls,
            messages: last.messages,
            rollouts: last.rollouts,
            interventions: last.interventions,
            sink,
        }
    }

    pub fn emit(&mut self, event: Event) -> Result<()> {
        self.emit_ref(&event)
    }

    /// `emit`, for an event the caller keeps.
    pub fn emit_ref(&mut self, event: &Event) -> Result<()> {
        let t = log_time(self.task, self.seq);
        self.seq += 1;
        self.sink.emit(t, event)
    }

    pub fn next_node(&mut self) -> u64 {
        self.nodes += 1;
        task_scoped_id(self.task, self.nodes - 1)
    }

    pub fn next_call(&mut self) -> u64 {
        self.calls += 1;
        task_scoped_id(self.task, self.calls - 1)
    }

    pub fn next_message(&mut self) -> u64 {
        self.messages += 1;
        task_scoped_id(self.task, self.messages - 1)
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
