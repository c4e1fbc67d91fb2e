//! WGS-84 geodesy, the local ENU frame, the navigation frame of a path AB and heading
//! conventions.
//!
//! Units: angles in radians inside (use [`Lla::from_deg`] at the edge), lengths in m.
//! Frames (see `docs/control.md`, "Frames and headings"):
//! - [`Lla`]: geodetic latitude, longitude, ellipsoidal height on WGS-84.
//! - [`Ecef`]: earth-centred earth-fixed, m.
//! - [`Enu`]: local east-north-up at a reference point ([`EnuFrame`]), m.
//! - navigation frame ([`NavFrame`], seed 000 eq 9-11): origin at A, X along AB,
//!   Y = X rotated +90° (left of travel), right-handed with Z up.
//!
//! Headings: receivers report degrees clockwise from true north; every heading inside
//! fieldctl is radians counter-clockwise from the X (east, or path) axis, wrapped to
//! (-pi, pi].

use core::f64::consts::{PI, TAU};

/// WGS-84 semi-major axis, m.
pub const WGS84_A: f64 = 6_378_137.0;
/// WGS-84 flattening.
pub const WGS84_F: f64 = 1.0 / 298.257_223_563;
/// WGS-84 semi-minor axis, m.
pub const WGS84_B: f64 = WGS84_A * (1.0 - WGS84_F);
/// First eccentricity squared.
pub const WGS84_E2: f64 = WGS84_F * (2.0 - WGS84_F);
/// Second eccentricity squared.
pub const WGS84_EP2: f64 = WGS84_E2 / (1.0 - WGS84_E2);

/// Shortest path AB from which a navigation frame is built, m. Below this the
/// direction of AB is dominated by receiver noise (RTK: ~1-2 cm).
pub const MIN_PATH_LENGTH_M: f64 = 0.1;

/// Iteration bound of the ECEF -> LLA solution (Bowring's parametric-latitude
/// iteration converges to < 1e-12 rad in 2-3 steps near the earth's surface).
const ECEF_TO_LLA_MAX_ITER: usize = 8;

/// Errors of the geodesy module.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
pub enum GeoError {
    /// A coordinate or heading is NaN or infinite.
    #[error("{field} is not finite")]
    NonFinite {
        /// Name of the offending value.
        field: &'static str,
    },
    /// Latitude outside [-90°, 90°].
    #[error("latitude {lat_deg} deg is outside [-90, 90] deg")]
    LatitudeOutOfRange {
        /// The rejected latitude, degrees.
        lat_deg: f64,
    },
    /// An ECEF point too close to the earth's centre to have a geodetic position.
    #[error("ECEF point {radius_m} m from the earth's centre has no usable geodetic position")]
    NearEarthCentre {
        /// Distance from the earth's centre, m.
        radius_m: f64,
    },
    /// Path points A and B coincide (closer than [`MIN_PATH_LENGTH_M`]).
    #[error("path A-B is {length_m} m long; at least {min_m} m is needed for a direction")]
    DegeneratePath {
        /// Horizontal distance between A and B, m.
        length_m: f64,
        /// The minimum, [`MIN_PATH_LENGTH_M`].
        min_m: f64,
    },
}

fn finite(v: f64, field: &'static str) -> Result<f64, GeoError> {
    if v.is_finite() {
        Ok(v)
    } else {
        Err(GeoError::NonFinite { field })
    }
}

/// Wraps an angle to (-pi, pi]. Non-finite input gives NaN.
pub fn wrap_pi(a: f64) -> f64 {
    if !a.is_finite() {
        return f64::NAN;
    }
    let r = a - TAU * libm::floor((a + PI) / TAU);
    // r is in [-pi, pi) up to rounding; fold the lower end onto +pi.
    if r <= -PI {
        r + TAU
    } else if r > PI {
        r - TAU
    } else {
        r
    }
}

/// Geodetic position on WGS-84: latitude and longitude in rad, ellipsoidal height in m.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lla {
    /// Geodetic latitude, rad, in [-pi/2, pi/2].
    pub lat: f64,
    /// Longitude, rad, in (-pi, pi].
    pub lon: f64,
    /// Height above the ellipsoid, m.
    pub alt: f64,
}

impl Lla {
    /// Validated position from radians; longitude is wrapped to (-pi, pi].
    pub fn new(lat_rad: f64, lon_rad: f64, alt_m: f64) -> Result<Self, GeoError> {
        let lat = finite(lat_rad, "latitude")?;
        let lon = finite(lon_rad, "longitude")?;
        let alt = finite(alt_m, "altitude")?;
        if !(-PI / 2.0..=PI / 2.0).contains(&lat) {
            return Err(GeoError::LatitudeOutOfRange {
                lat_deg: lat.to_degrees(),
            });
        }
        Ok(Self {
            lat,
            lon: wrap_pi(lon),
            alt,
        })
    }

    /// Validated position from degrees (as receivers report it) and metres.
    pub fn from_deg(lat_deg: f64, lon_deg: f64, alt_m: f64) -> Result<Self, GeoError> {
        let lat = finite(lat_deg, "latitude")?;
        let lon = finite(lon_deg, "longitude")?;
        if !(-90.0..=90.0).contains(&lat) {
            return Err(GeoError::LatitudeOutOfRange { lat_deg: lat });
        }
        Self::new(lat.to_radians(), lon.to_radians(), alt_m)
    }

    /// Latitude in degrees.
    pub fn lat_deg(&self) -> f64 {
        self.lat.to_degrees()
    }

    /// Longitude in degrees.
    pub fn lon_deg(&self) -> f64 {
        self.lon.to_degrees()
    }

    /// Earth-centred earth-fixed coordinates (closed form).
    pub fn to_ecef(&self) -> Ecef {
        let (slat, clat) = libm::sincos(self.lat);
        let (slon, clon) = libm::sincos(self.lon);
        let n = WGS84_A / libm::sqrt(1.0 - WGS84_E2 * slat * slat);
        Ecef {
            x: (n + self.alt) * clat * clon,
            y: (n + self.alt) * clat * slon,
            z: (n * (1.0 - WGS84_E2) + self.alt) * slat,
        }
    }
}

/// Earth-centred earth-fixed coordinates, m.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ecef {
    /// Towards lat 0, lon 0, m.
    pub x: f64,
    /// Towards lat 0, lon 90° E, m.
    pub y: f64,
    /// Towards the north pole, m.
    pub z: f64,
}

impl Ecef {
    /// Geodetic position (Bowring's iteration on the parametric latitude, bounded to
    /// a fixed number of steps). Fails for non-finite input and for points within
    /// 100 km of the earth's centre.
    pub fn to_lla(&self) -> Result<Lla, GeoError> {
        let x = finite(self.x, "ecef x")?;
        let y = finite(self.y, "ecef y")?;
        let z = finite(self.z, "ecef z")?;
        let p = libm::hypot(x, y);
        let radius = libm::hypot(p, z);
        if radius < 100_000.0 {
            return Err(GeoError::NearEarthCentre { radius_m: radius });
        }
        let lon = libm::atan2(y, x);
        let mut beta = libm::atan2(z, (1.0 - WGS84_F) * p);
        let mut lat = 0.0;
        for _ in 0..ECEF_TO_LLA_MAX_ITER {
            let (sb, cb) = libm::sincos(beta);
            let new_lat = libm::atan2(
                z + WGS84_EP2 * WGS84_B * sb * sb * sb,
                p - WGS84_E2 * WGS84_A * cb * cb * cb,
            );
            let (sl, cl) = libm::sincos(new_lat);
            beta = libm::atan2((1.0 - WGS84_F) * sl, cl);
            let done = libm::fabs(new_lat - lat) < 1e-14;
            lat = new_lat;
            if done {
                break;
            }
        }
        let (sl, cl) = libm::sincos(lat);
        // h = p cos(lat) + z sin(lat) - a^2/N: well conditioned at all latitudes.
        let alt = p * cl + z * sl - WGS84_A * libm::sqrt(1.0 - WGS84_E2 * sl * sl);
        Lla::new(lat, lon, alt)
    }
}

/// Local east-north-up coordinates relative to an [`EnuFrame`] origin, m.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Enu {
    /// East, m.
    pub e: f64,
    /// North, m.
    pub n: f64,
    /// Up (along the ellipsoid normal at the origin), m.
    pub u: f64,
}

impl Enu {
    /// A point in the ENU frame.
    pub const fn new(e: f64, n: f64, u: f64) -> Self {
        Self { e, n, u }
    }

    /// All three coordinates are finite.
    pub fn is_finite(&self) -> bool {
        self.e.is_finite() && self.n.is_finite() && self.u.is_finite()
    }
}

/// Local ENU tangent frame at a reference point (the path start A, or a base station).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EnuFrame {
    origin: Lla,
    origin_ecef: Ecef,
    slat: f64,
    clat: f64,
    slon: f64,
    clon: f64,
}

impl EnuFrame {
    /// Frame with its origin at `origin`.
    pub fn new(origin: Lla) -> Self {
        let (slat, clat) = libm::sincos(origin.lat);
        let (slon, clon) = libm::sincos(origin.lon);
        Self {
            origin,
            origin_ecef: origin.to_ecef(),
            slat,
            clat,
            slon,
            clon,
        }
    }

    /// The reference point.
    pub fn origin(&self) -> Lla {
        self.origin
    }

    /// ECEF -> ENU (rotation of the ECEF difference vector).
    pub fn enu_from_ecef(&self, p: &Ecef) -> Enu {
        let dx = p.x - self.origin_ecef.x;
        let dy = p.y - self.origin_ecef.y;
        let dz = p.z - self.origin_ecef.z;
        let (sf, cf, sl, cl) = (self.slat, self.clat, self.slon, self.clon);
        Enu {
            e: -sl * dx + cl * dy,
            n: -sf * cl * dx - sf * sl * dy + cf * dz,
            u: cf * cl * dx + cf * sl * dy + sf * dz,
        }
    }

    /// ENU -> ECEF (transpose rotation plus origin).
    pub fn ecef_from_enu(&self, p: &Enu) -> Ecef {
        let (sf, cf, sl, cl) = (self.slat, self.clat, self.slon, self.clon);
        Ecef {
            x: self.origin_ecef.x - sl * p.e - sf * cl * p.n + cf * cl * p.u,
            y: self.origin_ecef.y + cl * p.e - sf * sl * p.n + cf * sl * p.u,
            z: self.origin_ecef.z + cf * p.n + sf * p.u,
        }
    }

    /// LLA -> ENU.
    pub fn enu_from_lla(&self, p: &Lla) -> Enu {
        self.enu_from_ecef(&p.to_ecef())
    }

    /// ENU -> LLA; fails for non-finite input.
    pub fn lla_from_enu(&self, p: &Enu) -> Result<Lla, GeoError> {
        if !p.is_finite() {
            return Err(GeoError::NonFinite { field: "enu" });
        }
        self.ecef_from_enu(p).to_lla()
    }

    /// ENU heading (rad, counter-clockwise from east, in this frame) of a true heading
    /// (deg clockwise from true north) measured by a receiver at `at`.
    ///
    /// Unlike [`enu_heading_from_true_deg`] this accounts for meridian convergence:
    /// north at `at` is not exactly north at the frame origin (about
    /// `Δlon·sin(lat)`, 0.026° at 5 km east of the origin at 34° N).
    pub fn enu_heading_at(&self, at: &Lla, true_deg: f64) -> Result<f64, GeoError> {
        let h = finite(true_deg, "heading")?.to_radians();
        let (sh, ch) = libm::sincos(h);
        // Unit vector of the heading in the local ENU of `at`, rotated to ECEF.
        let (sf, cf) = libm::sincos(at.lat);
        let (sl, cl) = libm::sincos(at.lon);
        let (e, n) = (sh, ch);
        let dx = -sl * e - sf * cl * n;
        let dy = cl * e - sf * sl * n;
        let dz = cf * n;
        // ... and into this frame's ENU (only the horizontal part matters).
        let (sf0, cf0, sl0, cl0) = (self.slat, self.clat, self.slon, self.clon);
        let e0 = -sl0 * dx + cl0 * dy;
        let n0 = -sf0 * cl0 * dx - sf0 * sl0 * dy + cf0 * dz;
        Ok(wrap_pi(libm::atan2(n0, e0)))
    }
}

/// ENU heading (rad, counter-clockwise from east, (-pi, pi]) of a receiver heading
/// (deg, clockwise from true north): `wrap(pi/2 - rad(true_deg))`.
pub fn enu_heading_from_true_deg(true_deg: f64) -> Result<f64, GeoError> {
    let d = finite(true_deg, "heading")?;
    Ok(wrap_pi(PI / 2.0 - d.to_radians()))
}

/// Receiver convention (deg clockwise from true north, [0, 360)) of an ENU heading.
pub fn true_deg_from_enu_heading(enu_rad: f64) -> Result<f64, GeoError> {
    let h = finite(enu_rad, "heading")?;
    let d = 90.0 - h.to_degrees();
    let r = d - 360.0 * libm::floor(d / 360.0);
    Ok(if r >= 360.0 { r - 360.0 } else { r })
}

/// Navigation frame of the path A -> B (seed 000 eq 9-11): origin A, X along AB,
/// Y = X rotated +90° (left of travel). A point's nav coordinates (x, y) are its
/// distance along the path from A and its signed lateral offset (positive left).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NavFrame {
    a_e: f64,
    a_n: f64,
    theta_s: f64,
    c: f64,
    s: f64,
    length: f64,
}

impl NavFrame {
    /// Frame of the path from `a` to `b` (ENU, heights ignored). Fails if A and B are
    /// closer than [`MIN_PATH_LENGTH_M`] or not finite.
    pub fn new(a: Enu, b: Enu) -> Result<Self, GeoError> {
        if !a.is_finite() {
            return Err(GeoError::NonFinite {
                field: "path point A",
            });
        }
        if !b.is_finite() {
            return Err(GeoError::NonFinite {
                field: "path point B",
            });
        }
        let de = b.e - a.e;
        let dn = b.n - a.n;
        let length = libm::hypot(de, dn);
        if length < MIN_PATH_LENGTH_M {
            return Err(GeoError::DegeneratePath {
                length_m: length,
                min_m: MIN_PATH_LENGTH_M,
            });
        }
        // eq 9 with atan2 so that every quadrant of AB is handled.
        let theta_s = libm::atan2(dn, de);
        Ok(Self {
            a_e: a.e,
            a_n: a.n,
            theta_s,
            c: de / length,
            s: dn / length,
            length,
        })
    }

    /// ENU frame at A and the nav frame of A -> B, from two receiver positions.
    pub fn from_lla(a: Lla, b: Lla) -> Result<(EnuFrame, Self), GeoError> {
        let enu = EnuFrame::new(a);
        let nav = Self::new(Enu::new(0.0, 0.0, 0.0), enu.enu_from_lla(&b))?;
        Ok((enu, nav))
    }

    /// Path heading theta_s in ENU (rad, counter-clockwise from east), eq 9.
    pub fn theta_s(&self) -> f64 {
        self.theta_s
    }

    /// Horizontal length of AB, m.
    pub fn length(&self) -> f64 {
        self.length
    }

    /// ENU -> nav (x along AB, y left of AB), eq 11: `T^-1 · p`.
    pub fn to_nav(&self, p: &Enu) -> (f64, f64) {
        let de = p.e - self.a_e;
        let dn = p.n - self.a_n;
        (self.c * de + self.s * dn, -self.s * de + self.c * dn)
    }

    /// Nav -> ENU (height 0), eq 10: `T · (x, y, 1)`.
    pub fn from_nav(&self, x: f64, y: f64) -> Enu {
        Enu::new(
            self.a_e + self.c * x - self.s * y,
            self.a_n + self.s * x + self.c * y,
            0.0,
        )
    }

    /// Nav-frame heading (rad, counter-clockwise from the X axis, (-pi, pi]) of an ENU
    /// heading: `wrap(theta - theta_s)`. For a tower this is e_theta of eq 13.
    pub fn nav_heading(&self, enu_heading: f64) -> Result<f64, GeoError> {
        Ok(wrap_pi(finite(enu_heading, "heading")? - self.theta_s))
    }

    /// ENU heading of a nav-frame heading: `wrap(h + theta_s)`.
    pub fn enu_heading(&self, nav_heading: f64) -> Result<f64, GeoError> {
        Ok(wrap_pi(finite(nav_heading, "heading")? + self.theta_s))
    }

    /// Heading error e_theta = theta - theta_s (eq 13) of a receiver heading in degrees
    /// clockwise from true north, wrapped to (-pi, pi]; positive = turned left of AB.
    pub fn nav_heading_error(&self, true_deg: f64) -> Result<f64, GeoError> {
        self.nav_heading(enu_heading_from_true_deg(true_deg)?)
    }
}
