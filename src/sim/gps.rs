//! The simulated GPS receiver: NMEA 0183 GGA and RMC sentences (talker GP) of the vehicle's
//! true position, at a configurable rate, with configurable Gaussian position noise, from the
//! scenario's geodetic origin. The daemon's GPS task reads them exactly as it reads a real
//! receiver, so the simulation exercises the same parsing and fix checks.

use crate::control::{Enu, LocalFrame};
use crate::rng::Rng;

/// Appends `*HH\r\n`: the XOR of the bytes between `$` and `*`, two upper-case hex digits.
pub fn with_checksum(body: &str) -> String {
    let sum = body.bytes().fold(0u8, |a, b| a ^ b);
    format!("${body}*{sum:02X}\r\n")
}

fn lat_field(lat_deg: f64) -> (String, char) {
    let hemi = if lat_deg < 0.0 { 'S' } else { 'N' };
    let a = lat_deg.abs();
    let deg = a.floor();
    let min = (a - deg) * 60.0;
    // Seven decimals of minutes: 0.2 mm, finer than any receiver, so the parse round trip
    // is limited by f64 and not by the field.
    (format!("{:02}{:010.7}", deg as u32, min), hemi)
}

fn lon_field(lon_deg: f64) -> (String, char) {
    let hemi = if lon_deg < 0.0 { 'W' } else { 'E' };
    let a = lon_deg.abs();
    let deg = a.floor();
    let min = (a - deg) * 60.0;
    (format!("{:03}{:010.7}", deg as u32, min), hemi)
}

/// UTC time of day and date from milliseconds since the Unix epoch.
fn utc_parts(t_ms: u64) -> (String, String) {
    let secs = t_ms / 1000;
    let ms = t_ms % 1000;
    let (h, m, s) = ((secs / 3600) % 24, (secs / 60) % 60, secs % 60);
    let days = (secs / 86_400) as i64;
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let mo = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(mo <= 2);
    (
        format!("{h:02}{m:02}{s:02}.{:02}", ms / 10),
        format!("{d:02}{mo:02}{:02}", y.rem_euclid(100)),
    )
}

/// A simulated receiver.
#[derive(Clone, Debug)]
pub struct SimGps {
    frame: LocalFrame,
    noise_m: f64,
    period_ms: u64,
    next_ms: u64,
    rng: Rng,
}

impl SimGps {
    pub fn new(frame: LocalFrame, rate_hz: f64, noise_m: f64, seed: u64) -> Self {
        let period_ms = (1000.0 / rate_hz.max(0.01)).round().max(1.0) as u64;
        Self {
            frame,
            noise_m,
            period_ms,
            next_ms: 0,
            rng: Rng::new(seed),
        }
    }

    /// The sentences due at `t_ms` (GGA, RMC, then HDT), or none between fixes.
    pub fn poll(&mut self, t_ms: u64, truth: Enu, speed_mps: f64, heading_deg: f64) -> Vec<String> {
        if t_ms < self.next_ms {
            return Vec::new();
        }
        self.next_ms = t_ms - t_ms % self.period_ms + self.period_ms;
        let noisy = Enu::new(
            truth.x_m + self.noise_m * self.rng.normal(),
            truth.y_m + self.noise_m * self.rng.normal(),
        );
        let ll = self.frame.to_latlon(noisy);
        let (lat, ns) = lat_field(ll.lat_deg);
        let (lon, ew) = lon_field(ll.lon_deg);
        let (time, date) = utc_parts(t_ms);
        let hdop = if self.noise_m > 0.0 {
            (self.noise_m / 0.5).clamp(0.6, 9.9)
        } else {
            0.8
        };
        let knots = speed_mps.abs() / 0.514_444;
        vec![
            with_checksum(&format!(
                "GPGGA,{time},{lat},{ns},{lon},{ew},1,09,{hdop:.1},850.0,M,36.0,M,,"
            )),
            with_checksum(&format!(
                "GPRMC,{time},A,{lat},{ns},{lon},{ew},{knots:.3},{:.1},{date},,,A",
                heading_deg.rem_euclid(360.0)
            )),
            // A GNSS compass (dual antenna) reports the true heading also at standstill,
            // where a course over ground means nothing.
            with_checksum(&format!("GPHDT,{:.2},T", heading_deg.rem_euclid(360.0))),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::LatLon;

    #[test]
    fn checksum_matches_a_known_sentence() {
        let s = with_checksum("GPGGA,092750.000,5321.6802,N,00630.3372,W,1,8,1.03,61.7,M,55.2,M,,");
        assert_eq!(
            s,
            "$GPGGA,092750.000,5321.6802,N,00630.3372,W,1,8,1.03,61.7,M,55.2,M,,*76\r\n"
        );
    }

    #[test]
    fn sentences_come_at_the_configured_rate_and_carry_the_position() {
        let frame = LocalFrame::new(LatLon::new(39.8914, 32.7760));
        let mut g = SimGps::new(frame, 5.0, 0.0, 1);
        let t0 = 1_765_000_000_000u64;
        let first = g.poll(t0, Enu::new(10.0, 20.0), 1.0, 90.0);
        assert_eq!(first.len(), 3);
        assert!(first[0].starts_with("$GPGGA,") && first[1].starts_with("$GPRMC,"));
        assert!(first[2].starts_with("$GPHDT,90.00,T*"), "{}", first[2]);
        assert!(g.poll(t0 + 100, Enu::new(10.0, 20.0), 1.0, 90.0).is_empty());
        assert_eq!(g.poll(t0 + 200, Enu::new(10.0, 20.0), 1.0, 90.0).len(), 3);
        // The latitude field decodes back to the position to better than a millimetre.
        let f: Vec<&str> = first[0].split(',').collect();
        let lat = f[2][..2].parse::<f64>().unwrap() + f[2][2..].parse::<f64>().unwrap() / 60.0;
        let lon = f[4][..3].parse::<f64>().unwrap() + f[4][3..].parse::<f64>().unwrap() / 60.0;
        let p = frame.to_enu(LatLon::new(lat, lon));
        assert!(
            (p.x_m - 10.0).abs() < 1e-3 && (p.y_m - 20.0).abs() < 1e-3,
            "{p:?}"
        );
    }

    #[test]
    fn utc_date_and_time_fields() {
        // 2026-12-13 19:17:54.250 UTC
        let (t, d) = utc_parts(1_797_189_474_250);
        assert_eq!(t, "19:17:54.25".replace(':', ""));
        assert_eq!(d, "131226");
    }
}
