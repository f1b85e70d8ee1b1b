//! WGS84 geodetic coordinates and the local ENU frame (x east, y north, metres) the controller
//! navigates in. Exact conversions through earth-centred earth-fixed (ECEF) coordinates, so a
//! mission kilometres from its origin has no flat-earth error; plus bearings and distances in
//! the local frame.

/// WGS84 semi-major axis.
const A_M: f64 = 6_378_137.0;
/// WGS84 flattening.
const F: f64 = 1.0 / 298.257_223_563;
const E2: f64 = F * (2.0 - F);

/// A geodetic position, degrees and metres above the ellipsoid.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LatLon {
    pub lat_deg: f64,
    pub lon_deg: f64,
}

impl LatLon {
    pub fn new(lat_deg: f64, lon_deg: f64) -> Self {
        Self { lat_deg, lon_deg }
    }

    /// Latitude in [-90, 90], longitude in [-180, 180], both finite.
    pub fn is_valid(&self) -> bool {
        self.lat_deg.is_finite()
            && self.lon_deg.is_finite()
            && self.lat_deg.abs() <= 90.0
            && self.lon_deg.abs() <= 180.0
    }
}

/// A point of the local frame: metres east and north of the origin.
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct Enu {
    pub x_m: f64,
    pub y_m: f64,
}

impl Enu {
    pub fn new(x_m: f64, y_m: f64) -> Self {
        Self { x_m, y_m }
    }

    pub fn distance_m(self, other: Enu) -> f64 {
        (other.x_m - self.x_m).hypot(other.y_m - self.y_m)
    }

    /// Compass bearing from `self` to `other`: degrees clockwise from north in [0, 360).
    pub fn bearing_deg(self, other: Enu) -> f64 {
        let b = (other.x_m - self.x_m)
            .atan2(other.y_m - self.y_m)
            .to_degrees();
        b.rem_euclid(360.0)
    }

    /// The point `distance_m` away along compass `heading_deg`.
    pub fn offset(self, heading_deg: f64, distance_m: f64) -> Enu {
        let (s, c) = heading_deg.to_radians().sin_cos();
        Enu::new(self.x_m + distance_m * s, self.y_m + distance_m * c)
    }
}

fn to_ecef(p: LatLon, h_m: f64) -> [f64; 3] {
    let (sl, cl) = p.lat_deg.to_radians().sin_cos();
    let (so, co) = p.lon_deg.to_radians().sin_cos();
    let n = A_M / (1.0 - E2 * sl * sl).sqrt();
    [
        (n + h_m) * cl * co,
        (n + h_m) * cl * so,
        (n * (1.0 - E2) + h_m) * sl,
    ]
}

fn from_ecef(e: [f64; 3]) -> (LatLon, f64) {
    let [x, y, z] = e;
    let lon = y.atan2(x);
    let p = x.hypot(y);
    // Iterate latitude; converges to sub-millimetre in a few steps near the surface.
    let mut lat = z.atan2(p * (1.0 - E2));
    let mut h = 0.0;
    for _ in 0..6 {
        let s = lat.sin();
        let n = A_M / (1.0 - E2 * s * s).sqrt();
        h = p / lat.cos() - n;
        lat = z.atan2(p * (1.0 - E2 * n / (n + h)));
    }
    (LatLon::new(lat.to_degrees(), lon.to_degrees()), h)
}

/// The local tangent plane at a geodetic origin.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LocalFrame {
    origin: LatLon,
    origin_ecef: [f64; 3],
    sin_lat: f64,
    cos_lat: f64,
    sin_lon: f64,
    cos_lon: f64,
}

impl LocalFrame {
    pub fn new(origin: LatLon) -> Self {
        let (sin_lat, cos_lat) = origin.lat_deg.to_radians().sin_cos();
        let (sin_lon, cos_lon) = origin.lon_deg.to_radians().sin_cos();
        Self {
            origin,
            origin_ecef: to_ecef(origin, 0.0),
            sin_lat,
            cos_lat,
            sin_lon,
            cos_lon,
        }
    }

    pub fn origin(&self) -> LatLon {
        self.origin
    }

    /// Geodetic position (on the ellipsoid) to local east/north metres.
    pub fn to_enu(&self, p: LatLon) -> Enu {
        let e = to_ecef(p, 0.0);
        let d = [
            e[0] - self.origin_ecef[0],
            e[1] - self.origin_ecef[1],
            e[2] - self.origin_ecef[2],
        ];
        let east = -self.sin_lon * d[0] + self.cos_lon * d[1];
        let north = -self.sin_lat * self.cos_lon * d[0] - self.sin_lat * self.sin_lon * d[1]
            + self.cos_lat * d[2];
        Enu::new(east, north)
    }

    /// Local east/north metres (on the tangent plane) back to a geodetic position.
    pub fn to_latlon(&self, p: Enu) -> LatLon {
        let (e, n) = (p.x_m, p.y_m);
        let d = [
            -self.sin_lon * e - self.sin_lat * self.cos_lon * n,
            self.cos_lon * e - self.sin_lat * self.sin_lon * n,
            self.cos_lat * n,
        ];
        let ecef = [
            self.origin_ecef[0] + d[0],
            self.origin_ecef[1] + d[1],
            self.origin_ecef[2] + d[2],
        ];
        from_ecef(ecef).0
    }
}

/// Signed smallest difference `to - from` of two compass angles, in (-180, 180]; positive
/// means `to` is clockwise (to the right) of `from`.
pub fn angle_diff_deg(from_deg: f64, to_deg: f64) -> f64 {
    let d = (to_deg - from_deg).rem_euclid(360.0);
    if d > 180.0 {
        d - 360.0
    } else {
        d
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn origin_maps_to_zero_and_back() {
        let f = LocalFrame::new(LatLon::new(39.8895, 32.7807));
        let z = f.to_enu(f.origin());
        assert!(z.x_m.abs() < 1e-6 && z.y_m.abs() < 1e-6);
        let back = f.to_latlon(Enu::new(0.0, 0.0));
        assert!((back.lat_deg - 39.8895).abs() < 1e-10);
    }

    #[test]
    fn round_trip_is_exact_to_a_millimetre_over_kilometres() {
        let f = LocalFrame::new(LatLon::new(39.8895, 32.7807));
        for (e, n) in [
            (10.0, 0.0),
            (0.0, 25.0),
            (-1500.0, 2200.0),
            (3000.0, -3000.0),
        ] {
            let ll = f.to_latlon(Enu::new(e, n));
            let p = f.to_enu(ll);
            // The tangent plane and the ellipsoid part by h ~ d^2/2R (0.7 m at 3 km) in height,
            // which the horizontal round trip does not see beyond millimetres.
            assert!(
                (p.x_m - e).abs() < 2e-3 && (p.y_m - n).abs() < 2e-3,
                "{e},{n}: {p:?}"
            );
        }
    }

    #[test]
    fn one_millidegree_of_latitude_is_about_111_m_north() {
        let f = LocalFrame::new(LatLon::new(0.0, 0.0));
        let p = f.to_enu(LatLon::new(0.001, 0.0));
        assert!((p.y_m - 110.574).abs() < 0.01, "{p:?}");
        assert!(p.x_m.abs() < 1e-6);
        let q = f.to_enu(LatLon::new(0.0, 0.001));
        assert!((q.x_m - 111.319).abs() < 0.01, "{q:?}");
    }

    #[test]
    fn bearings_are_compass_degrees() {
        let o = Enu::new(0.0, 0.0);
        assert_eq!(o.bearing_deg(Enu::new(0.0, 1.0)), 0.0);
        assert_eq!(o.bearing_deg(Enu::new(1.0, 0.0)), 90.0);
        assert_eq!(o.bearing_deg(Enu::new(0.0, -1.0)), 180.0);
        assert_eq!(o.bearing_deg(Enu::new(-1.0, 0.0)), 270.0);
        let p = o.offset(90.0, 2.0);
        assert!((p.x_m - 2.0).abs() < 1e-12 && p.y_m.abs() < 1e-12);
    }

    #[test]
    fn angle_difference_wraps() {
        assert_eq!(angle_diff_deg(350.0, 10.0), 20.0);
        assert_eq!(angle_diff_deg(10.0, 350.0), -20.0);
        assert_eq!(angle_diff_deg(0.0, 180.0), 180.0);
        assert!(!LatLon::new(91.0, 0.0).is_valid());
        assert!(!LatLon::new(f64::NAN, 0.0).is_valid());
    }
}
