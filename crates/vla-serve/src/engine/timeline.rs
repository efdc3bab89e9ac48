//! A stream's action timeline: the chunk it sent last and the control step that chunk starts
//! at, so the next chunk can be joined to what the robot is executing; and each model's
//! running latency, from which a stream that does not state its delay gets one.

use std::sync::{Mutex, PoisonError};

use vla_models::chunking::{cross_fade, Joined};

use crate::request::chunking::{JoinPlan, Method};

/// What one answer's chunk is for on the robot's clock.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Placement {
    /// The control step of the first action (the observation's).
    pub start_timestep: u64,
    pub delay_steps: usize,
    /// `delay_steps` came from the running latency and the control rate.
    pub delay_estimated: bool,
    /// Rows `0..frozen_steps` are the committed actions, exactly.
    pub frozen_steps: usize,
    /// Rows after those that mix in the previous chunk.
    pub blended_steps: usize,
    /// `none`, `crossfade` or `rtc`.
    pub join: &'static str,
}

impl Placement {
    pub fn json(&self) -> serde_json::Value {
        serde_json::json!({
            "start_timestep": self.start_timestep,
            "delay_steps": self.delay_steps,
            "delay_estimated": self.delay_estimated,
            "frozen_steps": self.frozen_steps,
            "blended_steps": self.blended_steps,
            "join": self.join,
        })
    }
}

/// The last chunk a stream sent.
#[derive(Clone, Debug, Default)]
pub struct Timeline {
    last: Option<(String, u64, Vec<Vec<f64>>)>,
}

impl Timeline {
    /// The committed actions of `model`'s last chunk from step `t` on. A step before that
    /// chunk's start, or timestep 0, starts a new episode: nothing is committed.
    pub fn committed(&mut self, model: &str, t: u64) -> Vec<Vec<f64>> {
        let Some((m, start, rows)) = &self.last else { return vec![] };
        if m != model || t == 0 || t < *start {
            self.last = None;
            return vec![];
        }
        rows.iter().skip((t - start) as usize).cloned().collect()
    }

    pub fn remember(&mut self, model: &str, start: u64, rows: &[Vec<f64>]) {
        self.last = Some((model.to_string(), start, rows.to_vec()));
    }
}

/// Joins the model's chunk to the plan's committed actions. RTC has already guided the chunk
/// toward them; the frozen rows are then copied so they match exactly.
pub fn join(plan: &JoinPlan, chunk: &[Vec<f64>]) -> (Joined, Placement) {
    let joined = match plan.method {
        Method::Plain => Joined { actions: chunk.to_vec(), frozen: 0, blended: 0 },
        Method::Crossfade { schedule, execution_horizon } => cross_fade(chunk, &plan.prev, plan.delay, schedule, execution_horizon),
        Method::Rtc(_) => freeze(chunk, &plan.prev, plan.delay),
    };
    let placement = Placement {
        start_timestep: plan.start_timestep,
        delay_steps: plan.delay,
        delay_estimated: plan.delay_estimated,
        frozen_steps: joined.frozen,
        blended_steps: joined.blended,
        join: plan.method.name(),
    };
    (joined, placement)
}

/// The guided chunk with its first `d` rows replaced by the committed ones; the guidance
/// blended the overlap after them.
fn freeze(chunk: &[Vec<f64>], prev: &[Vec<f64>], delay: usize) -> Joined {
    let frozen = delay.min(prev.len()).min(chunk.len());
    let mut actions = chunk.to_vec();
    actions[..frozen].clone_from_slice(&prev[..frozen]);
    let blended = prev.len().min(chunk.len()) - frozen;
    Joined { actions, frozen, blended }
}

/// A model's request latency, smoothed: the figure a stream's delay estimate uses.
#[derive(Debug, Default)]
pub struct RunningLatency {
    seconds: Mutex<Option<f64>>,
}

impl RunningLatency {
    /// Weight of the newest request: recent enough to follow load, smooth enough to ignore
    /// one slow frame.
    const WEIGHT: f64 = 0.2;

    pub fn observe(&self, seconds: f64) {
        let mut s = self.seconds.lock().unwrap_or_else(PoisonError::into_inner);
        *s = Some(s.map_or(seconds, |old| old + Self::WEIGHT * (seconds - old)));
    }

    pub fn seconds(&self) -> Option<f64> {
        *self.seconds.lock().unwrap_or_else(PoisonError::into_inner)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_stream_remembers_its_last_chunk_from_the_step_on() {
        let mut t = Timeline::default();
        assert!(t.committed("m", 5).is_empty());
        let rows: Vec<Vec<f64>> = (0..4).map(|i| vec![i as f64]).collect();
        t.remember("m", 10, &rows);
        assert_eq!(t.committed("m", 12), rows[2..].to_vec());
        assert!(t.committed("m", 15).is_empty(), "past the chunk");
        assert!(t.committed("other", 12).is_empty());
        t.remember("m", 10, &rows);
        assert!(t.committed("m", 0).is_empty(), "timestep 0 starts an episode");
        assert!(t.committed("m", 12).is_empty(), "and forgets the old one");
    }

    #[test]
    fn running_latency_smooths() {
        let l = RunningLatency::default();
        assert_eq!(l.seconds(), None);
        l.observe(1.0);
        l.observe(2.0);
        assert!((l.seconds().unwrap_or(0.0) - 1.2).abs() < 1e-12);
    }

    #[test]
    fn rtc_chunks_get_the_frozen_rows_exactly() {
        let chunk = vec![vec![0.5]; 4];
        let prev = vec![vec![0.1], vec![0.2], vec![0.3]];
        let j = freeze(&chunk, &prev, 2);
        assert_eq!((j.frozen, j.blended, &j.actions[..2], &j.actions[2..]), (2, 1, &prev[..2], &chunk[2..]));
    }
}
