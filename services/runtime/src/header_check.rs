//! The loops' check of each received sample's header, per publisher: a sequence number that does
//! not increase (going backwards, or repeated) and a stamp later than the reception (both sides
//! read the same CLOCK_MONOTONIC, so a stamp from the future is garbage) make the sample refused.
//! A new publisher (a restarted peer has a new iceoryx2 publisher id) starts its count over.
//! Pure and allocation-free; the loops decide what a refusal does (the controller gives its safe
//! output, the plant ignores the command and lets its watchdog act) and say so.

use wmr_shared_types::Header;

/// A stamp later than the reception by more than this is from the future, ns (1 ms: the two
/// loops share one clock; this only absorbs the read order of two cores).
pub const MAX_FUTURE_STAMP_NS: u64 = 1_000_000;

/// Reason bits of a refusal (an `Event`'s `value[0]` for [`EventKind::InputRefused`]).
///
/// [`EventKind::InputRefused`]: wmr_shared_types::EventKind::InputRefused
pub mod refusal {
    /// The sequence number did not increase for the same publisher.
    pub const SEQUENCE_NOT_INCREASING: u32 = 1 << 0;
    /// The stamp lies more than [`super::MAX_FUTURE_STAMP_NS`] after the reception.
    pub const STAMP_FROM_THE_FUTURE: u32 = 1 << 1;
    /// The caller judged the values implausible (the plant: a command's voltage NaN, infinite or
    /// beyond `plant.watchdog.max_abs_command_v`).
    pub const IMPLAUSIBLE_VALUE: u32 = 1 << 2;
}

/// What [`HeaderCheck::check`] decided.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HeaderVerdict {
    /// A new sample: use it.
    Fresh {
        /// It comes from another publisher than the previous ones (a restarted peer).
        new_publisher: bool,
    },
    /// Garbage: do not use it.
    Refused {
        /// [`refusal`] bits.
        reasons: u32,
        /// The first refusal since the last fresh sample (report it once per episode).
        first_in_episode: bool,
    },
}

/// Per-publisher sequence and stamp check of one topic.
#[derive(Debug, Clone, Default)]
pub struct HeaderCheck {
    publisher: Option<u128>,
    last_seq: u64,
    refusing: bool,
    refused_total: u64,
}

impl HeaderCheck {
    /// Checks a sample from `publisher` received at `received_ns`; `values_plausible` is the
    /// caller's verdict on its values where it judges them here (`true` where it judges them
    /// elsewhere): implausible values are refused like a bad header, in the same episodes.
    pub fn check(
        &mut self,
        publisher: u128,
        header: &Header,
        received_ns: u64,
        values_plausible: bool,
    ) -> HeaderVerdict {
        let new_publisher = self.publisher.is_some_and(|p| p != publisher);
        if self.publisher != Some(publisher) {
            self.publisher = Some(publisher);
            self.last_seq = 0;
        }
        let mut reasons = 0;
        if header.seq <= self.last_seq {
            reasons |= refusal::SEQUENCE_NOT_INCREASING;
        }
        if header.stamp_ns > received_ns.saturating_add(MAX_FUTURE_STAMP_NS) {
            reasons |= refusal::STAMP_FROM_THE_FUTURE;
        }
        if !values_plausible {
            reasons |= refusal::IMPLAUSIBLE_VALUE;
        }
        if reasons != 0 {
            self.refused_total += 1;
            let first_in_episode = !self.refusing;
            self.refusing = true;
            return HeaderVerdict::Refused {
                reasons,
                first_in_episode,
            };
        }
        self.last_seq = header.seq;
        self.refusing = false;
        HeaderVerdict::Fresh { new_publisher }
    }

    /// Samples refused so far.
    pub fn refused_total(&self) -> u64 {
        self.refused_total
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use wmr_shared_types::ProcessId;

    fn header(seq: u64, stamp_ns: u64) -> Header {
        Header::new(ProcessId::Plant, seq, stamp_ns)
    }

    #[test]
    fn sequence_numbers_must_increase_per_publisher() {
        let mut c = HeaderCheck::default();
        assert_eq!(
            c.check(7, &header(1, 10), 20, true),
            HeaderVerdict::Fresh {
                new_publisher: false
            }
        );
        assert_eq!(
            c.check(7, &header(5, 10), 20, true),
            HeaderVerdict::Fresh {
                new_publisher: false
            }
        );
        // Backwards, then repeated: refused, reported once.
        assert_eq!(
            c.check(7, &header(3, 10), 20, true),
            HeaderVerdict::Refused {
                reasons: refusal::SEQUENCE_NOT_INCREASING,
                first_in_episode: true
            }
        );
        assert_eq!(
            c.check(7, &header(5, 10), 20, true),
            HeaderVerdict::Refused {
                reasons: refusal::SEQUENCE_NOT_INCREASING,
                first_in_episode: false
            }
        );
        assert_eq!(
            c.check(7, &header(6, 10), 20, true),
            HeaderVerdict::Fresh {
                new_publisher: false
            }
        );
        // A restarted publisher starts over at 1.
        assert_eq!(
            c.check(8, &header(1, 10), 20, true),
            HeaderVerdict::Fresh {
                new_publisher: true
            }
        );
        assert_eq!(c.refused_total(), 2);
    }

    #[test]
    fn stamps_from_the_future_are_refused() {
        let mut c = HeaderCheck::default();
        let now = 5_000_000_000;
        assert!(matches!(
            c.check(1, &header(1, now + MAX_FUTURE_STAMP_NS), now, true),
            HeaderVerdict::Fresh { .. }
        ));
        assert_eq!(
            c.check(1, &header(2, now + MAX_FUTURE_STAMP_NS + 1), now, true),
            HeaderVerdict::Refused {
                reasons: refusal::STAMP_FROM_THE_FUTURE,
                first_in_episode: true
            }
        );
        assert_eq!(
            c.check(1, &header(1, u64::MAX), now, true),
            HeaderVerdict::Refused {
                reasons: refusal::STAMP_FROM_THE_FUTURE | refusal::SEQUENCE_NOT_INCREASING,
                first_in_episode: false
            }
        );
        // Old stamps are fine (a sample may wait in the buffer).
        assert!(matches!(
            c.check(1, &header(2, 1), now, true),
            HeaderVerdict::Fresh { .. }
        ));
        // Implausible values are refused like a bad header; the sequence does not advance.
        assert_eq!(
            c.check(1, &header(3, now), now, false),
            HeaderVerdict::Refused {
                reasons: refusal::IMPLAUSIBLE_VALUE,
                first_in_episode: true
            }
        );
        assert!(matches!(
            c.check(1, &header(3, now), now, true),
            HeaderVerdict::Fresh { .. }
        ));
    }
}
