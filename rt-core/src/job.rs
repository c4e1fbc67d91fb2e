//! Sprayer job sequencer: the finite-state machine of seed 001 Table 1.
//!
//! | state | meaning                 | motion               | pump |
//! |-------|-------------------------|----------------------|------|
//! | Start | start-up, waiting       | stopped              | off  |
//! | S1    | non-spray path          | straight drive       | off  |
//! | S2    | spray path              | straight drive       | on   |
//! | S3    | line change             | translate / diagonal | off  |
//! | Stop  | job done or fault       | stopped              | off  |
//!
//! Transitions, evaluated in this order on every step:
//!
//! 1. `Stop` is latched: it stays, whatever the input, until [`JobFsm::reset`] (the
//!    operator re-arms).
//! 2. Any fault in the input → `Stop` with that fault, from every state.
//! 3. `Start` waits (no state change) until the operator's `run` is set and the
//!    position is valid; then it goes to the state of the current segment
//!    (Transit → S1, Spray → S2, Translate/Diagonal → S3), or to `Stop` (done) if the
//!    route is already finished.
//! 4. In S1/S2/S3: position lost → `Stop` (fault `PositionLost`); `run` cleared →
//!    `Stop` (halted by the operator); route finished → `Stop` (done); otherwise the
//!    state follows the current segment's kind.

use crate::route::{Direction, SegmentKind};

/// FSM state (seed 001 Table 1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JobState {
    /// Start-up: stopped, pump off, waiting for run and a valid position.
    Start,
    /// Straight drive, pump off (lead-in, transit).
    S1,
    /// Straight drive and spray, pump on.
    S2,
    /// Line change (translation or diagonal), pump off.
    S3,
    /// Stopped, pump off; latched until reset.
    Stop,
}

/// A fault that stops the job.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JobFault {
    /// The position fix was lost or is stale.
    PositionLost,
    /// The machine left the route (cross-track beyond its limit).
    OffRoute,
    /// A controller refused its input (non-finite, out of range).
    Controller,
    /// The steering or a drive reported a fault.
    Actuator,
    /// The supervisor commanded a safe stop.
    SafeStop,
}

/// Why the job is stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopCause {
    /// The route is finished.
    Done,
    /// The operator cleared `run` while the job was running.
    Halted,
    /// A fault.
    Fault(JobFault),
}

/// What the chassis does.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MotionMode {
    /// Stand still.
    Stopped,
    /// Drive straight along the row, forward or in reverse.
    Straight(Direction),
    /// Move sideways, wheels at 90°.
    Translate,
    /// Move diagonally along an oblique headland edge.
    Diagonal,
}

/// Input of one FSM step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JobInput {
    /// Operator's run command (armed and started).
    pub run: bool,
    /// A valid, fresh position is available.
    pub position_valid: bool,
    /// Kind of the current route segment.
    pub kind: SegmentKind,
    /// Direction of the current route segment.
    pub direction: Direction,
    /// The route is finished.
    pub route_done: bool,
    /// A fault detected this step, if any.
    pub fault: Option<JobFault>,
}

/// Output of one FSM step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JobOutput {
    /// State after the step.
    pub state: JobState,
    /// Why the job stopped, when `state == Stop`.
    pub cause: Option<StopCause>,
    /// Motion mode for the chassis.
    pub motion: MotionMode,
    /// Spray pump on.
    pub pump: bool,
    /// The state changed in this step.
    pub changed: bool,
}

/// The job FSM.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JobFsm {
    state: JobState,
    cause: Option<StopCause>,
}

impl Default for JobFsm {
    fn default() -> Self {
        Self::new()
    }
}

impl JobFsm {
    /// A new FSM in `Start`.
    pub const fn new() -> Self {
        Self {
            state: JobState::Start,
            cause: None,
        }
    }

    /// Current state.
    pub fn state(&self) -> JobState {
        self.state
    }

    /// Why it stopped, if it did.
    pub fn cause(&self) -> Option<StopCause> {
        self.cause
    }

    /// The output for the current state (no transition).
    pub fn output(&self, direction: Direction, kind: SegmentKind, changed: bool) -> JobOutput {
        let (motion, pump) = match self.state {
            JobState::Start | JobState::Stop => (MotionMode::Stopped, false),
            JobState::S1 => (MotionMode::Straight(direction), false),
            JobState::S2 => (MotionMode::Straight(direction), true),
            JobState::S3 => (
                if kind == SegmentKind::Diagonal {
                    MotionMode::Diagonal
                } else {
                    MotionMode::Translate
                },
                false,
            ),
        };
        JobOutput {
            state: self.state,
            cause: self.cause,
            motion,
            pump,
            changed,
        }
    }

    /// One step of the FSM.
    pub fn step(&mut self, input: &JobInput) -> JobOutput {
        let before = self.state;
        if self.state != JobState::Stop {
            if let Some(f) = input.fault {
                self.stop(StopCause::Fault(f));
            } else if self.state == JobState::Start {
                if input.run && input.position_valid {
                    if input.route_done {
                        self.stop(StopCause::Done);
                    } else {
                        self.state = state_for(input.kind);
                    }
                }
            } else if !input.position_valid {
                self.stop(StopCause::Fault(JobFault::PositionLost));
            } else if !input.run {
                self.stop(StopCause::Halted);
            } else if input.route_done {
                self.stop(StopCause::Done);
            } else {
                self.state = state_for(input.kind);
            }
        }
        self.output(input.direction, input.kind, self.state != before)
    }

    /// Force a stop with `cause` (e.g. from a safety path outside the normal inputs).
    pub fn stop(&mut self, cause: StopCause) {
        if self.state != JobState::Stop {
            self.state = JobState::Stop;
            self.cause = Some(cause);
        }
    }

    /// Operator re-arm: back to `Start`, cause cleared.
    pub fn reset(&mut self) {
        *self = Self::new();
    }
}

fn state_for(kind: SegmentKind) -> JobState {
    match kind {
        SegmentKind::Transit => JobState::S1,
        SegmentKind::Spray => JobState::S2,
        SegmentKind::Translate | SegmentKind::Diagonal => JobState::S3,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ALL_FAULTS: [JobFault; 5] = [
        JobFault::PositionLost,
        JobFault::OffRoute,
        JobFault::Controller,
        JobFault::Actuator,
        JobFault::SafeStop,
    ];

    fn input(kind: SegmentKind) -> JobInput {
        JobInput {
            run: true,
            position_valid: true,
            kind,
            direction: Direction::Forward,
            route_done: false,
            fault: None,
        }
    }

    /// An FSM driven into `state`.
    fn in_state(state: JobState) -> JobFsm {
        let mut f = JobFsm::new();
        let kind = match state {
            JobState::Start => return f,
            JobState::S1 => SegmentKind::Transit,
            JobState::S2 => SegmentKind::Spray,
            JobState::S3 => SegmentKind::Translate,
            JobState::Stop => {
                f.step(&JobInput {
                    route_done: true,
                    ..input(SegmentKind::Spray)
                });
                assert_eq!(f.state(), JobState::Stop);
                return f;
            }
        };
        f.step(&input(kind));
        assert_eq!(f.state(), state);
        f
    }

    #[test]
    fn start_waits_for_run_and_position() {
        let mut f = JobFsm::new();
        for (run, pos) in [(false, false), (true, false), (false, true)] {
            let o = f.step(&JobInput {
                run,
                position_valid: pos,
                ..input(SegmentKind::Spray)
            });
            assert_eq!(o.state, JobState::Start);
            assert_eq!(
                (o.motion, o.pump, o.changed),
                (MotionMode::Stopped, false, false)
            );
        }
    }

    #[test]
    fn start_enters_state_of_segment() {
        for (kind, state) in [
            (SegmentKind::Transit, JobState::S1),
            (SegmentKind::Spray, JobState::S2),
            (SegmentKind::Translate, JobState::S3),
            (SegmentKind::Diagonal, JobState::S3),
        ] {
            let mut f = JobFsm::new();
            let o = f.step(&input(kind));
            assert_eq!(o.state, state);
            assert!(o.changed);
        }
        let mut f = JobFsm::new();
        let o = f.step(&JobInput {
            route_done: true,
            ..input(SegmentKind::Spray)
        });
        assert_eq!((o.state, o.cause), (JobState::Stop, Some(StopCause::Done)));
    }

    #[test]
    fn outputs_match_table1() {
        let mut f = JobFsm::new();
        let o = f.step(&input(SegmentKind::Transit));
        assert_eq!(
            (o.motion, o.pump),
            (MotionMode::Straight(Direction::Forward), false)
        );
        let o = f.step(&input(SegmentKind::Spray));
        assert_eq!((o.state, o.pump), (JobState::S2, true));
        let o = f.step(&input(SegmentKind::Translate));
        assert_eq!(
            (o.state, o.motion, o.pump),
            (JobState::S3, MotionMode::Translate, false)
        );
        let o = f.step(&input(SegmentKind::Diagonal));
        assert_eq!(
            (o.state, o.motion, o.pump),
            (JobState::S3, MotionMode::Diagonal, false)
        );
        let o = f.step(&JobInput {
            direction: Direction::Reverse,
            ..input(SegmentKind::Spray)
        });
        assert_eq!(
            (o.state, o.motion, o.pump),
            (JobState::S2, MotionMode::Straight(Direction::Reverse), true)
        );
        let o = f.step(&input(SegmentKind::Transit));
        assert_eq!((o.state, o.pump), (JobState::S1, false));
    }

    #[test]
    fn running_states_follow_segments_and_finish() {
        for s in [JobState::S1, JobState::S2, JobState::S3] {
            for (kind, next) in [
                (SegmentKind::Transit, JobState::S1),
                (SegmentKind::Spray, JobState::S2),
                (SegmentKind::Translate, JobState::S3),
                (SegmentKind::Diagonal, JobState::S3),
            ] {
                let mut f = in_state(s);
                assert_eq!(f.step(&input(kind)).state, next, "{s:?} on {kind:?}");
            }
            let mut f = in_state(s);
            let o = f.step(&JobInput {
                route_done: true,
                ..input(SegmentKind::Spray)
            });
            assert_eq!((o.state, o.cause), (JobState::Stop, Some(StopCause::Done)));
            assert!(!o.pump);
        }
    }

    #[test]
    fn every_fault_stops_every_state() {
        for s in [JobState::Start, JobState::S1, JobState::S2, JobState::S3] {
            for fault in ALL_FAULTS {
                let mut f = in_state(s);
                let o = f.step(&JobInput {
                    fault: Some(fault),
                    ..input(SegmentKind::Spray)
                });
                assert_eq!(o.state, JobState::Stop, "{s:?} {fault:?}");
                assert_eq!(o.cause, Some(StopCause::Fault(fault)));
                assert_eq!((o.motion, o.pump), (MotionMode::Stopped, false));
            }
        }
        // a fault in Start stops even without run and position
        let mut f = JobFsm::new();
        let o = f.step(&JobInput {
            run: false,
            position_valid: false,
            fault: Some(JobFault::SafeStop),
            ..input(SegmentKind::Spray)
        });
        assert_eq!(o.state, JobState::Stop);
    }

    #[test]
    fn position_loss_and_halt_stop_running_states() {
        for s in [JobState::S1, JobState::S2, JobState::S3] {
            let mut f = in_state(s);
            let o = f.step(&JobInput {
                position_valid: false,
                ..input(SegmentKind::Spray)
            });
            assert_eq!(o.cause, Some(StopCause::Fault(JobFault::PositionLost)));
            let mut f = in_state(s);
            let o = f.step(&JobInput {
                run: false,
                ..input(SegmentKind::Spray)
            });
            assert_eq!(
                (o.state, o.cause),
                (JobState::Stop, Some(StopCause::Halted))
            );
        }
    }

    #[test]
    fn stop_is_latched_until_reset() {
        let mut f = in_state(JobState::S2);
        f.step(&JobInput {
            fault: Some(JobFault::OffRoute),
            ..input(SegmentKind::Spray)
        });
        // healthy input, other faults, route done: nothing leaves Stop or changes cause
        for inp in [
            input(SegmentKind::Spray),
            input(SegmentKind::Transit),
            JobInput {
                fault: Some(JobFault::Actuator),
                ..input(SegmentKind::Spray)
            },
            JobInput {
                route_done: true,
                ..input(SegmentKind::Spray)
            },
        ] {
            let o = f.step(&inp);
            assert_eq!(o.state, JobState::Stop);
            assert_eq!(o.cause, Some(StopCause::Fault(JobFault::OffRoute)));
            assert!(!o.pump && !o.changed);
        }
        f.stop(StopCause::Done);
        assert_eq!(f.cause(), Some(StopCause::Fault(JobFault::OffRoute)));
        f.reset();
        assert_eq!((f.state(), f.cause()), (JobState::Start, None));
        assert_eq!(f.step(&input(SegmentKind::Spray)).state, JobState::S2);
    }
}
