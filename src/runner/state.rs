//! What a run carries from stage to stage besides its data: the events it
//! sends, the time each stage took and the warnings the stages gave.

use std::collections::BTreeMap;
use std::future::Future;
use std::time::Instant;

use super::{EventSink, Stage, StageState};
use crate::pipeline::result::{Warning, WarningCode};

/// Stage events, timings and warnings of one run.
pub struct RunState<'a> {
    events: &'a dyn EventSink,
    pub timings: BTreeMap<String, f64>,
    pub warnings: Vec<Warning>,
}

impl<'a> RunState<'a> {
    pub fn new(events: &'a dyn EventSink) -> Self {
        Self {
            events,
            timings: BTreeMap::new(),
            warnings: Vec::new(),
        }
    }

    pub fn warn(&mut self, code: WarningCode, message: impl Into<String>) {
        self.warnings.push(Warning::new(code, message));
    }

    /// [`RunState::warn`], unless the same warning was given already (by an earlier round).
    pub fn warn_once(&mut self, code: WarningCode, message: impl Into<String>) {
        let warning = Warning::new(code, message);
        if !self.warnings.contains(&warning) {
            self.warnings.push(warning);
        }
    }

    /// Runs one stage, sending its events and adding its wall time (a stage
    /// that runs in several rounds adds up).
    pub async fn timed<T>(&mut self, stage: Stage, work: impl Future<Output = T>) -> T {
        let previous = Stage::ALL.iter().position(|s| *s == stage).unwrap_or(0) as f64 / Stage::ALL.len() as f64;
        self.events.stage(stage, StageState::Started, 0.0, previous);
        let started = Instant::now();
        let out = work.await;
        self.finish(stage, started.elapsed().as_secs_f64() * 1000.0);
        out
    }

    /// Reports a stage that ran elsewhere (the decode at admission) as finished.
    pub fn ran_before(&mut self, stage: Stage, elapsed_ms: f64) {
        self.events.stage(stage, StageState::Started, 0.0, 0.0);
        self.finish(stage, elapsed_ms);
    }

    fn finish(&mut self, stage: Stage, elapsed_ms: f64) {
        *self.timings.entry(stage.name().to_string()).or_insert(0.0) += elapsed_ms;
        self.events
            .stage(stage, StageState::Finished, elapsed_ms, stage.progress_after());
    }
}
