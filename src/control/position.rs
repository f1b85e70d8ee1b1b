//! From NMEA sentences to the controller's position estimate: which fixes are good enough
//! (quality, HDOP, status), and where the heading comes from.
//!
//! Acceptance: the receiver must report a fix (GGA quality > 0, RMC/GLL status A), the GGA
//! quality must be at least `min_fix_quality` and not one of `refuse_qualities` (by default
//! 6 = estimated/dead reckoning, 7 = manual input, 8 = simulator: none is a measured
//! position), and the HDOP must be a number no larger than `max_hdop`. RMC and GLL carry no
//! quality or HDOP: they are judged by the last GGA's (a receiver that sends no GGA at all
//! is judged by its status only).
//!
//! Heading: a true heading sentence (HDT, from a GNSS compass or a gyro) always wins and
//! stays valid for `HEADING_HOLD_MS`; without one, the course over ground of RMC/VTG is used
//! while the robot moves faster than `course_min_speed_mps` (below that a GNSS course is
//! noise) and the last heading is kept while it stands. A robot with neither source has no
//! heading until it first moves, and the controller holds it (fix failsafe): mount a GNSS
//! compass, or drive it a metre in manual mode.

use super::{Enu, LatLon, LocalFrame, Located};
use crate::nmea::{decode, Decoded, Position, Reject};

/// How long an HDT heading outranks the course over ground.
const HEADING_HOLD_MS: u64 = 2000;

/// What makes a fix acceptable.
#[derive(Clone, Debug, PartialEq)]
pub struct FixPolicy {
    pub max_hdop: f64,
    pub min_fix_quality: u8,
    /// GGA qualities refused even at or above `min_fix_quality` (`gps.refuse_qualities`).
    pub refuse_qualities: Vec<u8>,
    pub course_min_speed_mps: f64,
}

/// GGA qualities that are no measured position: 6 estimated (dead reckoning), 7 manual
/// input, 8 simulator. The default of `gps.refuse_qualities`.
pub const NOT_MEASURED_QUALITIES: [u8; 3] = [6, 7, 8];

/// Why the latest fix was refused (for logs and events).
#[derive(Clone, Debug, PartialEq)]
pub enum Refusal {
    NoFix,
    /// Below `min_fix_quality`.
    Quality(u8),
    /// Listed in `refuse_qualities`.
    QualityRefused(u8),
    /// Above `max_hdop`, or not a number.
    Hdop(f64),
}

/// The NMEA name of a GGA quality, for messages.
fn quality_name(q: u8) -> &'static str {
    match q {
        0 => "invalid",
        1 => "GPS",
        2 => "DGPS",
        3 => "PPS",
        4 => "RTK fixed",
        5 => "RTK float",
        6 => "estimated",
        7 => "manual input",
        8 => "simulator",
        _ => "unknown",
    }
}

impl std::fmt::Display for Refusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Refusal::NoFix => write!(f, "receiver reports no fix"),
            Refusal::Quality(q) => write!(f, "fix quality {q} below the minimum"),
            Refusal::QualityRefused(q) => write!(
                f,
                "fix quality {q} ({}) is refused (gps.refuse_qualities)",
                quality_name(*q)
            ),
            Refusal::Hdop(h) if h.is_nan() => write!(f, "HDOP is not a number"),
            Refusal::Hdop(h) => write!(f, "HDOP {h:.1} above the maximum"),
        }
    }
}

/// The result of one NMEA line.
#[derive(Clone, Debug, PartialEq)]
pub enum LineOutcome {
    /// A position was accepted.
    Fix,
    /// A position was refused.
    Refused(Refusal),
    /// A heading was taken.
    Heading,
    /// Understood, nothing to use.
    Ignored,
    /// Bad checksum, truncated, unsupported, garbage.
    Rejected(Reject),
}

/// The position state built from the receiver's sentences.
#[derive(Clone, Debug)]
pub struct FixTracker {
    frame: LocalFrame,
    policy: FixPolicy,
    pub latest: Option<LatLon>,
    pub fix_quality: Option<u8>,
    pub hdop: Option<f64>,
    pub speed_mps: Option<f64>,
    heading_deg: Option<f64>,
    hdt_ms: Option<u64>,
    fix_ms: Option<u64>,
    fix_ok: bool,
    pub refusal: Option<Refusal>,
}

impl FixTracker {
    pub fn new(frame: LocalFrame, policy: FixPolicy) -> Self {
        Self {
            frame,
            policy,
            latest: None,
            fix_quality: None,
            hdop: None,
            speed_mps: None,
            heading_deg: None,
            hdt_ms: None,
            fix_ms: None,
            fix_ok: false,
            refusal: None,
        }
    }

    pub fn frame(&self) -> &LocalFrame {
        &self.frame
    }

    pub fn heading_deg(&self) -> Option<f64> {
        self.heading_deg
    }

    /// Takes one NMEA line that arrived at `t_ms`.
    pub fn on_line(&mut self, t_ms: u64, line: &str) -> LineOutcome {
        match decode(line) {
            Err(r) => LineOutcome::Rejected(r),
            Ok(Decoded::Other { .. }) => LineOutcome::Ignored,
            Ok(Decoded::Heading { heading_deg, .. }) => {
                self.heading_deg = Some(heading_deg);
                self.hdt_ms = Some(t_ms);
                LineOutcome::Heading
            }
            Ok(Decoded::Position(p)) => self.on_position(t_ms, &p),
        }
    }

    fn on_position(&mut self, t_ms: u64, p: &Position) -> LineOutcome {
        if let Some(q) = p.fix_quality {
            self.fix_quality = Some(q);
        }
        if p.hdop.is_some() {
            self.hdop = p.hdop;
        }
        if p.speed_mps.is_some() {
            self.speed_mps = p.speed_mps;
        }
        // RMC and GLL carry no quality: the last GGA's stands for theirs.
        let quality = p.fix_quality.or(self.fix_quality);
        let refusal = if !p.valid {
            Some(Refusal::NoFix)
        } else if let Some(q) = quality.filter(|q| *q < self.policy.min_fix_quality) {
            Some(Refusal::Quality(q))
        } else if let Some(q) = quality.filter(|q| self.policy.refuse_qualities.contains(q)) {
            Some(Refusal::QualityRefused(q))
        } else {
            // A NaN HDOP compares as nothing, so `h > max` alone would let it pass.
            self.hdop
                .filter(|h| h.is_nan() || *h > self.policy.max_hdop)
                .map(Refusal::Hdop)
        };
        self.fix_ms = Some(t_ms);
        if let Some(r) = refusal {
            self.fix_ok = false;
            self.refusal = Some(r.clone());
            return LineOutcome::Refused(r);
        }
        self.fix_ok = true;
        self.refusal = None;
        self.latest = Some(LatLon::new(p.lat, p.lon));
        let hdt_fresh = self
            .hdt_ms
            .is_some_and(|h| t_ms.saturating_sub(h) <= HEADING_HOLD_MS);
        if let (false, Some(course), Some(speed)) = (hdt_fresh, p.course_deg, p.speed_mps) {
            if speed >= self.policy.course_min_speed_mps && course.is_finite() {
                self.heading_deg = Some(course.rem_euclid(360.0));
            }
        }
        LineOutcome::Fix
    }

    /// The estimate for the controller: `None` until a position and a heading exist.
    pub fn located(&self) -> Option<Located> {
        let position = self.latest.map(|ll| self.frame.to_enu(ll))?;
        Some(Located {
            position,
            heading_deg: self.heading_deg?,
            fix_ms: self.fix_ms?,
            fix_ok: self.fix_ok,
        })
    }

    /// The position in the local frame, if any.
    pub fn position(&self) -> Option<Enu> {
        self.latest.map(|ll| self.frame.to_enu(ll))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::gps::with_checksum;

    fn tracker() -> FixTracker {
        FixTracker::new(
            LocalFrame::new(LatLon::new(39.8910, 32.7810)),
            FixPolicy {
                max_hdop: 5.0,
                min_fix_quality: 1,
                refuse_qualities: NOT_MEASURED_QUALITIES.to_vec(),
                course_min_speed_mps: 0.3,
            },
        )
    }

    const GOOD_GGA: &str = "GPGGA,120000.00,3953.4600,N,03246.8600,E,1,08,0.9,850.0,M,36.0,M,,";
    const GOOD_RMC: &str = "GPRMC,120000.00,A,3953.4600,N,03246.8600,E,0.0,0.0,131226,,,A";

    fn gga(quality: u8, hdop: &str) -> String {
        line(&format!(
            "GPGGA,120001.00,3953.4600,N,03246.8600,E,{quality},08,{hdop},850.0,M,36.0,M,,"
        ))
    }

    /// A tracker holding a good fix and a heading.
    fn located_tracker() -> FixTracker {
        let mut t = tracker();
        let _ = t.on_line(0, &line("GPHDT,10.0,T"));
        assert_eq!(t.on_line(0, &line(GOOD_GGA)), LineOutcome::Fix);
        assert!(t.located().is_some_and(|l| l.fix_ok));
        t
    }

    #[test]
    fn a_nan_hdop_fails_the_hdop_check() {
        for hdop in ["nan", "NaN"] {
            let mut t = located_tracker();
            let outcome = t.on_line(100, &gga(1, hdop));
            assert!(
                matches!(&outcome, LineOutcome::Refused(Refusal::Hdop(h)) if h.is_nan()),
                "HDOP {hdop}: {outcome:?}"
            );
            assert!(!t.located().is_some_and(|l| l.fix_ok), "HDOP {hdop}");
            // The RMC that follows has no HDOP of its own: the NaN still stands.
            assert!(matches!(
                t.on_line(110, &line(GOOD_RMC)),
                LineOutcome::Refused(Refusal::Hdop(_))
            ));
            assert!(!t.located().is_some_and(|l| l.fix_ok));
        }
        let r = Refusal::Hdop(f64::NAN).to_string();
        assert_eq!(r, "HDOP is not a number");
    }

    #[test]
    fn estimated_manual_and_simulator_qualities_are_not_fixes_by_default() {
        for q in NOT_MEASURED_QUALITIES {
            let mut t = located_tracker();
            assert_eq!(
                t.on_line(100, &gga(q, "0.9")),
                LineOutcome::Refused(Refusal::QualityRefused(q)),
                "quality {q}"
            );
            assert!(!t.located().is_some_and(|l| l.fix_ok), "quality {q}");
        }
        assert!(Refusal::QualityRefused(8).to_string().contains("simulator"));
        // Qualities 1 to 5 are measured fixes.
        for q in 1..=5 {
            let mut t = located_tracker();
            assert_eq!(
                t.on_line(100, &gga(q, "0.9")),
                LineOutcome::Fix,
                "quality {q}"
            );
        }
        // An empty list accepts them (e.g. a robot fed by a GNSS simulator on purpose).
        let mut t = tracker();
        t.policy.refuse_qualities.clear();
        let _ = t.on_line(0, &line("GPHDT,10.0,T"));
        assert_eq!(t.on_line(0, &gga(8, "0.9")), LineOutcome::Fix);
        assert!(t.located().is_some_and(|l| l.fix_ok));
    }

    #[test]
    fn rmc_and_gll_positions_follow_the_last_gga_quality() {
        let gll = line("GPGLL,3953.4600,N,03246.8600,E,120002.00,A,A");
        let mut t = located_tracker();
        assert!(matches!(
            t.on_line(100, &gga(6, "0.9")),
            LineOutcome::Refused(_)
        ));
        assert_eq!(
            t.on_line(110, &line(GOOD_RMC)),
            LineOutcome::Refused(Refusal::QualityRefused(6))
        );
        assert_eq!(
            t.on_line(120, &gll),
            LineOutcome::Refused(Refusal::QualityRefused(6))
        );
        assert!(!t.located().is_some_and(|l| l.fix_ok));
        // With a minimum of RTK fixed, a GPS-only GGA also refuses the RMC after it.
        let mut t = tracker();
        t.policy.min_fix_quality = 4;
        let _ = t.on_line(0, &line("GPHDT,10.0,T"));
        assert!(matches!(
            t.on_line(0, &gga(1, "0.9")),
            LineOutcome::Refused(_)
        ));
        assert_eq!(
            t.on_line(10, &line(GOOD_RMC)),
            LineOutcome::Refused(Refusal::Quality(1))
        );
        assert_eq!(t.on_line(20, &gga(4, "0.9")), LineOutcome::Fix);
        assert_eq!(t.on_line(30, &line(GOOD_RMC)), LineOutcome::Fix);
        assert_eq!(t.on_line(40, &gll), LineOutcome::Fix);
        // A receiver that sends no GGA is judged by its status.
        let mut t = tracker();
        assert_eq!(t.on_line(0, &line(GOOD_RMC)), LineOutcome::Fix);
    }

    fn line(body: &str) -> String {
        with_checksum(body).trim_end().to_string()
    }

    #[test]
    fn a_good_fix_with_a_heading_locates_the_robot() {
        let mut t = tracker();
        assert_eq!(
            t.on_line(
                1000,
                &line("GPGGA,120000.00,3953.4600,N,03246.8600,E,1,08,0.9,850.0,M,36.0,M,,")
            ),
            LineOutcome::Fix
        );
        assert!(t.located().is_none(), "no heading yet");
        assert_eq!(t.on_line(1001, &line("GPHDT,45.0,T")), LineOutcome::Heading);
        let l = t.located().expect("located");
        assert!(l.fix_ok && l.fix_ms == 1000 && l.heading_deg == 45.0);
        // 39 deg 53.46' N is 0.0000 deg + 0.4600'/60 north of the origin: about 0 m east.
        assert!(
            l.position.y_m.abs() < 1.0 && l.position.x_m.abs() < 1.0,
            "{l:?}"
        );
    }

    #[test]
    fn no_fix_low_quality_and_high_hdop_are_refused() {
        let mut t = tracker();
        let _ = t.on_line(0, &line("GPHDT,10.0,T"));
        let _ = t.on_line(
            0,
            &line("GPGGA,120000.00,3953.4600,N,03246.8600,E,1,08,0.9,850.0,M,36.0,M,,"),
        );
        assert!(t.located().is_some_and(|l| l.fix_ok));
        assert_eq!(
            t.on_line(
                100,
                &line("GPGGA,120001.00,3953.4600,N,03246.8600,E,1,08,9.9,850.0,M,36.0,M,,")
            ),
            LineOutcome::Refused(Refusal::Hdop(9.9))
        );
        let l = t.located().expect("still a position");
        assert!(!l.fix_ok, "refused fix must stop the robot");
        assert_eq!(
            t.on_line(
                200,
                &line("GPRMC,120002.00,V,3953.4600,N,03246.8600,E,0.0,0.0,131226,,,N")
            ),
            LineOutcome::Refused(Refusal::NoFix)
        );
        assert_eq!(
            t.on_line(
                300,
                &line("GPGGA,120003.00,3953.4600,N,03246.8600,E,1,08,0.9,850.0,M,36.0,M,,")
            ),
            LineOutcome::Fix
        );
        assert!(t.located().is_some_and(|l| l.fix_ok && l.fix_ms == 300));
        assert!(matches!(
            t.on_line(400, "$GPGGA,garbage*00"),
            LineOutcome::Rejected(_)
        ));
    }

    #[test]
    fn course_over_ground_is_the_heading_only_when_moving_and_without_hdt() {
        let mut t = tracker();
        let _ = t.on_line(
            0,
            &line("GPRMC,120000.00,A,3953.4600,N,03246.8600,E,0.1,90.0,131226,,,A"),
        );
        assert_eq!(t.heading_deg(), None, "0.05 m/s: course is noise");
        let _ = t.on_line(
            100,
            &line("GPRMC,120000.10,A,3953.4600,N,03246.8600,E,2.0,90.0,131226,,,A"),
        );
        assert_eq!(t.heading_deg(), Some(90.0));
        let _ = t.on_line(200, &line("GPHDT,80.0,T"));
        let _ = t.on_line(
            300,
            &line("GPRMC,120000.30,A,3953.4600,N,03246.8600,E,2.0,90.0,131226,,,A"),
        );
        assert_eq!(
            t.heading_deg(),
            Some(80.0),
            "a fresh HDT outranks the course"
        );
        let _ = t.on_line(
            2300,
            &line("GPRMC,120002.30,A,3953.4600,N,03246.8600,E,2.0,95.0,131226,,,A"),
        );
        assert_eq!(t.heading_deg(), Some(95.0), "an old HDT gives way");
    }
}
