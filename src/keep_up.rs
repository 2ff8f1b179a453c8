//! Whether the policy kept up with the servo over a run: a run whose chunks never (or too
//! rarely) reached the servo in time moved little or nothing, and must not read as a clean run.
//!
//! The verdict comes from counts the run keeps anyway (chunks accepted by the servo, chunks the
//! worker refused as too old to send, starvations of the servo's queue), never from a timing
//! threshold of its own, so it says the same on a fast and on a slow machine for the same
//! behaviour.

use std::fmt;

/// What a run's worker and servo counted.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct KeepUpCounts {
    /// Inferences the worker finished.
    pub inferences: u64,
    /// Chunks the servo accepted.
    pub accepted: u64,
    /// Chunks the worker refused to send because their observation was older than
    /// `servo.max_chunk_age_s` (the inference took too long).
    pub stale: u64,
    /// Chunks the worker refused for breaking the servo's checks (a jump, a limit), not for age.
    pub refused: u64,
    /// Times the servo's queue ran dry while it was tracking.
    pub starvations: u64,
    /// The first inference (the warm-up), ms.
    pub first_inference_ms: f64,
    /// `servo.max_chunk_age_s`, ms.
    pub max_chunk_age_ms: f64,
}

/// How well the policy kept up.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum KeepUp {
    /// Every chunk the servo needed came in time.
    Kept,
    /// No chunk reached the servo: the arm never followed the policy.
    Never,
    /// Chunks came, but the queue ran dry or a large share of inferences was too late.
    Behind,
}

/// The share of inferences that may come too late before a run counts as fallen behind.
pub const STALE_SHARE_BEHIND: f64 = 0.25;

impl KeepUpCounts {
    /// The verdict: `Never` when no chunk was accepted (after at least one inference, or
    /// after none at all), `Behind` when the queue ran dry or more than
    /// [`STALE_SHARE_BEHIND`] of the inferences were refused as stale, else `Kept`.
    pub fn verdict(&self) -> KeepUp {
        if self.accepted == 0 {
            KeepUp::Never
        } else if self.starvations > 0
            || self.stale as f64 > STALE_SHARE_BEHIND * self.inferences.max(1) as f64
        {
            KeepUp::Behind
        } else {
            KeepUp::Kept
        }
    }

    /// The summary line: the verdict, its cause in numbers and what to change.
    pub fn report(&self) -> KeepUpReport<'_> {
        KeepUpReport(self)
    }
}

/// Exit code of a run that ended without a fault but in which the policy never, or too rarely,
/// kept up with the servo.
pub const EXIT_POLICY_BEHIND: u8 = 3;

/// A finished run's exit code: 1 when it ended on a fault (which says more than the policy's
/// pace), else [`EXIT_POLICY_BEHIND`] when the policy did not keep up, else 0.
pub fn exit_code(faulted: bool, keep_up: KeepUp) -> u8 {
    if faulted {
        1
    } else if keep_up != KeepUp::Kept {
        EXIT_POLICY_BEHIND
    } else {
        0
    }
}

/// [`KeepUpCounts::report`]'s text.
pub struct KeepUpReport<'a>(&'a KeepUpCounts);

impl fmt::Display for KeepUpReport<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let c = self.0;
        let fix = if c.refused > c.stale {
            // The chunks came in time but broke the servo's checks: not a question of speed.
            "most chunks broke the servo's checks (the warnings above say which): the \
             checkpoint's actions do not fit this robot's pose or limits; check the input \
             mapping and gripper units printed at start-up"
        } else {
            "the machine is too slow for this model: check the kernel set above (a CPU \
             without AVX2+FMA runs the library kernels), keep other load off its cores, \
             or raise servo.max_chunk_age_s (docs/machine.md)"
        };
        match c.verdict() {
            KeepUp::Kept => write!(
                f,
                "kept up ({} inferences, {} chunks accepted, {} too old, 0 starvations)",
                c.inferences, c.accepted, c.stale
            ),
            KeepUp::Never => write!(
                f,
                "NEVER KEPT UP: 0 chunks reached the servo in time ({} inferences, {} refused as \
                 older than servo.max_chunk_age_s = {:.0} ms, {} refused by the checks; first \
                 inference {:.0} ms), so the arm did not follow the policy; {fix}",
                c.inferences, c.stale, c.max_chunk_age_ms, c.refused, c.first_inference_ms
            ),
            KeepUp::Behind => write!(
                f,
                "FELL BEHIND: {} starvations of the servo's queue, {} of {} inferences refused as \
                 older than servo.max_chunk_age_s = {:.0} ms ({} chunks accepted); {fix}",
                c.starvations, c.stale, c.inferences, c.max_chunk_age_ms, c.accepted
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn counts(inferences: u64, accepted: u64, stale: u64, starvations: u64) -> KeepUpCounts {
        KeepUpCounts {
            inferences,
            accepted,
            stale,
            refused: 0,
            starvations,
            first_inference_ms: 4079.0,
            max_chunk_age_ms: 800.0,
        }
    }

    #[test]
    fn a_run_without_an_accepted_chunk_never_kept_up_and_says_why() {
        let c = counts(5, 0, 5, 0);
        assert_eq!(c.verdict(), KeepUp::Never);
        let text = c.report().to_string();
        assert!(
            text.contains("NEVER KEPT UP") && text.contains("5 refused"),
            "{text}"
        );
        assert!(
            text.contains("800 ms") && text.contains("4079 ms"),
            "{text}"
        );
        assert!(text.contains("max_chunk_age_s"), "{text}");
        // No inference at all is no better.
        assert_eq!(counts(0, 0, 0, 0).verdict(), KeepUp::Never);
        // Chunks in time that broke the servo's checks are not a slow machine.
        let refused = KeepUpCounts {
            refused: 259,
            ..counts(260, 0, 0, 0)
        };
        let text = refused.report().to_string();
        assert!(
            text.contains("259 refused by the checks")
                && text.contains("do not fit")
                && !text.contains("too slow"),
            "{text}"
        );
        assert!(c.report().to_string().contains("too slow"));
    }

    #[test]
    fn starvations_or_many_late_inferences_fall_behind() {
        assert_eq!(counts(100, 90, 0, 1).verdict(), KeepUp::Behind);
        assert_eq!(counts(100, 70, 26, 0).verdict(), KeepUp::Behind);
        // At the share itself, still kept.
        assert_eq!(counts(100, 75, 25, 0).verdict(), KeepUp::Kept);
        let text = counts(100, 90, 3, 2).report().to_string();
        assert!(
            text.contains("FELL BEHIND") && text.contains("2 starvations"),
            "{text}"
        );
    }

    #[test]
    fn a_fault_outranks_a_slow_policy_and_only_a_clean_run_exits_0() {
        assert_eq!(exit_code(true, KeepUp::Never), 1);
        assert_eq!(exit_code(true, KeepUp::Kept), 1);
        assert_eq!(exit_code(false, KeepUp::Never), EXIT_POLICY_BEHIND);
        assert_eq!(exit_code(false, KeepUp::Behind), EXIT_POLICY_BEHIND);
        assert_eq!(exit_code(false, KeepUp::Kept), 0);
    }

    #[test]
    fn a_run_that_kept_up_says_so() {
        let c = counts(300, 300, 0, 0);
        assert_eq!(c.verdict(), KeepUp::Kept);
        assert!(c.report().to_string().starts_with("kept up"));
    }
}
