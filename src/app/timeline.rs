//! The timeline: one t in [0, 1] for every time-dependent view. Its time changes only through
//! commands, applied once per frame.

use serde::{Deserialize, Serialize};

/// A change of the timeline's time, queued and applied once per frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum TimeCommand {
    Set(f32),
    /// Move by this many steps of 1/100.
    Step(i32),
    TogglePlay,
    Play(bool),
}

/// One time t in [0, 1] for every time-dependent view.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default)]
pub struct Timeline {
    pub t: f32,
    pub playing: bool,
    pub looping: bool,
    /// Units of t per second.
    pub speed: f32,
    #[serde(skip)]
    queue: Vec<TimeCommand>,
}

impl Default for Timeline {
    fn default() -> Self {
        Timeline { t: 0.0, playing: false, looping: true, speed: 0.25, queue: Vec::new() }
    }
}

impl Timeline {
    pub fn command(&mut self, c: TimeCommand) {
        self.queue.push(c);
    }
    /// Apply queued commands, then advance by `dt` seconds when playing. True if t changed.
    pub fn apply(&mut self, dt: f32) -> bool {
        let before = self.t;
        for c in std::mem::take(&mut self.queue) {
            match c {
                TimeCommand::Set(t) => {
                    self.t = t.clamp(0.0, 1.0);
                    self.playing = false;
                }
                TimeCommand::Step(n) => {
                    self.t = (self.t + n as f32 * 0.01).clamp(0.0, 1.0);
                    self.playing = false;
                }
                TimeCommand::TogglePlay => self.playing = !self.playing,
                TimeCommand::Play(p) => self.playing = p,
            }
        }
        if self.playing {
            let mut t = self.t + dt.max(0.0) * self.speed;
            if t > 1.0 {
                if self.looping {
                    t = t.fract();
                } else {
                    t = 1.0;
                    self.playing = false;
                }
            }
            self.t = t;
        }
        self.t != before
    }
}
