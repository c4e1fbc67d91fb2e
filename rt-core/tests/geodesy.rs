//! Geodesy against independent reference values.
//!
//! Reference vectors: PROJ via pyproj 3.7.2 (PROJ 9.5.1), EPSG:4979 -> EPSG:4978 and
//! the PROJ `topocentric` conversion; regenerate with `tests/tools/gen_geodesy_vectors.py`.
//! Closed-form textbook values: the equator/prime-meridian point is (a, 0, 0) and the
//! pole is (0, 0, b) with b = a(1 - f) = 6 356 752.314 245 m (WGS-84 definition,
//! NIMA TR8350.2 table 3.1).

use core::f64::consts::{FRAC_PI_2, PI};
use rt_core::geodesy::*;

// PROJ via pyproj 3.7.2 (PROJ 9.5.1): [lat deg, lon deg, h m] -> ECEF [x, y, z] m.
const ECEF_VECTORS: [([f64; 3], [f64; 3]); 7] = [
    (
        [34.0300, 113.8500, 85.0],
        [-2139570.8900, 4839613.8247, 3549252.4163],
    ),
    (
        [-33.8688, 151.2093, 40.0],
        [-4646080.3791, 2553222.3378, -3534394.6796],
    ),
    (
        [40.4168, -3.7038, 667.0],
        [4853180.0570, -314164.2986, 4113762.7298],
    ),
    (
        [-54.8019, -68.3030, 10.0],
        [1362205.1758, -3423592.2301, -5188711.5076],
    ),
    (
        [78.2232, 15.6267, 500.0],
        [1257797.5095, 351815.2869, 6222559.5207],
    ),
    ([0.0000, 0.0000, 0.0], [6378137.0000, 0.0000, 0.0000]),
    (
        [89.9000, 45.0000, -20.0],
        [7897.9283, 7897.9283, 6356722.5671],
    ),
];

// PROJ via pyproj 3.7.2 (PROJ 9.5.1), topocentric at lat 34.03, lon 113.85, h 85:
// [lat deg, lon deg, h m] -> ENU [e, n, u] m.
const ENU_REF: [f64; 3] = [34.0300, 113.8500, 85.0];
const ENU_VECTORS: [([f64; 3], [f64; 3]); 7] = [
    ([34.0300, 113.8500, 85.0], [0.0, 0.0, 0.0]),
    ([34.0600, 113.8800, 90.0], [2769.6323, 3328.1487, 3.5279]),
    ([34.0600, 113.8200, 80.0], [-2769.6280, 3328.1435, -6.4721]),
    (
        [34.0000, 113.8200, 70.0],
        [-2771.5738, -3327.3101, -16.4725],
    ),
    ([34.0000, 113.8800, 100.0], [2771.5869, -3327.3259, 13.5275]),
    ([34.0750, 113.8500, 85.0], [0.0, 4991.6163, -1.9602]),
    ([34.0300, 113.9042, 85.0], [5005.5603, 1.3249, -1.9621]),
];

fn lla(v: [f64; 3]) -> Lla {
    Lla::from_deg(v[0], v[1], v[2]).unwrap()
}

fn close(a: f64, b: f64, tol: f64, what: &str) {
    assert!((a - b).abs() <= tol, "{what}: {a} vs {b} (tol {tol})");
}

#[test]
fn lla_to_ecef_matches_proj() {
    for (l, x) in ECEF_VECTORS {
        let e = lla(l).to_ecef();
        // Vectors are printed to 0.1 mm.
        close(e.x, x[0], 2e-4, "x");
        close(e.y, x[1], 2e-4, "y");
        close(e.z, x[2], 2e-4, "z");
    }
}

#[test]
fn textbook_closed_form_points() {
    let eq = Lla::new(0.0, 0.0, 0.0).unwrap().to_ecef();
    close(eq.x, 6_378_137.0, 1e-9, "equator x");
    close(eq.y, 0.0, 1e-9, "equator y");
    let pole = Lla::new(FRAC_PI_2, 0.0, 0.0).unwrap().to_ecef();
    close(pole.z, 6_356_752.314_245, 1e-6, "pole z");
    close(WGS84_B, 6_356_752.314_245, 1e-6, "b");
    close(WGS84_E2, 0.006_694_379_990_14, 1e-14, "e^2");
    // And back: the pole and the equator invert exactly.
    let back = pole.to_lla().unwrap();
    close(back.lat, FRAC_PI_2, 1e-12, "pole lat");
    close(back.alt, 0.0, 1e-6, "pole alt");
    let back = eq.to_lla().unwrap();
    close(back.lat, 0.0, 1e-12, "eq lat");
    close(back.alt, 0.0, 1e-6, "eq alt");
}

#[test]
fn ecef_to_lla_inverts_proj_vectors() {
    for (l, x) in ECEF_VECTORS {
        let back = Ecef {
            x: x[0],
            y: x[1],
            z: x[2],
        }
        .to_lla()
        .unwrap();
        // 1e-9 deg is ~0.1 mm on the ground.
        close(back.lat_deg(), l[0], 1e-8, "lat");
        close(back.lon_deg(), l[1], 1e-8, "lon");
        close(back.alt, l[2], 5e-4, "alt");
    }
}

#[test]
fn lla_to_enu_matches_proj_topocentric_in_all_quadrants() {
    let frame = EnuFrame::new(lla(ENU_REF));
    for (l, r) in ENU_VECTORS {
        let p = frame.enu_from_lla(&lla(l));
        close(p.e, r[0], 2e-4, "e");
        close(p.n, r[1], 2e-4, "n");
        close(p.u, r[2], 2e-4, "u");
    }
}

#[test]
fn enu_round_trip_within_1mm_over_5km() {
    let frame = EnuFrame::new(lla(ENU_REF));
    let mut worst: f64 = 0.0;
    for i in 0..=40 {
        let ang = i as f64 * PI / 20.0;
        for r in [1.0, 500.0, 2_500.0, 5_000.0] {
            for u in [-30.0, 0.0, 45.0] {
                let p = Enu::new(r * ang.cos(), r * ang.sin(), u);
                let l = frame.lla_from_enu(&p).unwrap();
                let q = frame.enu_from_lla(&l);
                let d = ((p.e - q.e).powi(2) + (p.n - q.n).powi(2) + (p.u - q.u).powi(2)).sqrt();
                worst = worst.max(d);
            }
        }
    }
    assert!(worst < 1e-3, "round trip error {worst} m");
    // In fact the inverse is exact to rounding, far below the requirement.
    assert!(worst < 1e-6, "round trip error {worst} m");
}

#[test]
fn bad_input_gives_errors() {
    assert_eq!(
        Lla::from_deg(f64::NAN, 0.0, 0.0),
        Err(GeoError::NonFinite { field: "latitude" })
    );
    assert_eq!(
        Lla::from_deg(0.0, f64::INFINITY, 0.0),
        Err(GeoError::NonFinite { field: "longitude" })
    );
    assert_eq!(
        Lla::from_deg(0.0, 0.0, f64::NAN),
        Err(GeoError::NonFinite { field: "altitude" })
    );
    assert!(matches!(
        Lla::from_deg(90.5, 0.0, 0.0),
        Err(GeoError::LatitudeOutOfRange { .. })
    ));
    assert!(matches!(
        Ecef {
            x: 10.0,
            y: 0.0,
            z: 0.0
        }
        .to_lla(),
        Err(GeoError::NearEarthCentre { .. })
    ));
    assert!(matches!(
        Ecef {
            x: f64::NAN,
            y: 0.0,
            z: 0.0
        }
        .to_lla(),
        Err(GeoError::NonFinite { .. })
    ));
    let frame = EnuFrame::new(lla(ENU_REF));
    assert!(frame.lla_from_enu(&Enu::new(0.0, f64::NAN, 0.0)).is_err());
    let a = Enu::new(3.0, 4.0, 0.0);
    assert!(matches!(
        NavFrame::new(a, a),
        Err(GeoError::DegeneratePath { .. })
    ));
    assert!(matches!(
        NavFrame::new(a, Enu::new(3.05, 4.0, 0.0)),
        Err(GeoError::DegeneratePath { .. })
    ));
    assert!(NavFrame::new(a, Enu::new(f64::NAN, 4.0, 0.0)).is_err());
    assert!(enu_heading_from_true_deg(f64::NAN).is_err());
    assert!(true_deg_from_enu_heading(f64::INFINITY).is_err());
    let nav = NavFrame::new(a, Enu::new(13.0, 4.0, 0.0)).unwrap();
    assert!(nav.nav_heading_error(f64::NAN).is_err());
    // Longitude is normalised, not rejected.
    close(
        Lla::from_deg(0.0, 190.0, 0.0).unwrap().lon_deg(),
        -170.0,
        1e-12,
        "lon wrap",
    );
}

#[test]
fn nav_frame_axes_and_inverse_in_all_quadrants() {
    // (direction of AB in ENU, expected theta_s)
    let a = Enu::new(100.0, -50.0, 0.0);
    for (de, dn, theta) in [
        (10.0, 0.0, 0.0),
        (10.0, 10.0, PI / 4.0),
        (0.0, 10.0, PI / 2.0),
        (-10.0, 10.0, 3.0 * PI / 4.0),
        (-10.0, 0.0, PI),
        (-10.0, -10.0, -3.0 * PI / 4.0),
        (0.0, -10.0, -PI / 2.0),
        (10.0, -10.0, -PI / 4.0),
    ] {
        let b = Enu::new(a.e + de, a.n + dn, 3.0);
        let nav = NavFrame::new(a, b).unwrap();
        close(nav.theta_s(), theta, 1e-12, "theta_s");
        // A is the origin, B lies on +X at |AB|.
        let (x, y) = nav.to_nav(&a);
        close(x, 0.0, 1e-12, "A x");
        close(y, 0.0, 1e-12, "A y");
        let (x, y) = nav.to_nav(&b);
        close(x, (de * de + dn * dn).sqrt(), 1e-9, "B x");
        close(y, 0.0, 1e-9, "B y");
        // A point to the left of travel has y > 0: left = direction rotated +90°.
        let left = Enu::new(a.e - dn, a.n + de, 0.0);
        let (x, y) = nav.to_nav(&left);
        close(x, 0.0, 1e-9, "left x");
        close(y, (de * de + dn * dn).sqrt(), 1e-9, "left y");
        // from_nav inverts to_nav.
        let p = Enu::new(-1234.5, 987.25, 0.0);
        let (x, y) = nav.to_nav(&p);
        let q = nav.from_nav(x, y);
        close(q.e, p.e, 1e-9, "inverse e");
        close(q.n, p.n, 1e-9, "inverse n");
    }
}

#[test]
fn nav_frame_hand_example() {
    // Path AB pointing north-east; a point 1 m east of A is 1/sqrt2 along, 1/sqrt2 right.
    let nav = NavFrame::new(Enu::new(0.0, 0.0, 0.0), Enu::new(30.0, 30.0, 0.0)).unwrap();
    let (x, y) = nav.to_nav(&Enu::new(1.0, 0.0, 0.0));
    let h = 0.5f64.sqrt();
    close(x, h, 1e-12, "x");
    close(y, -h, 1e-12, "y");
}

#[test]
fn heading_conventions_all_quadrants() {
    // true deg clockwise from north -> ENU rad counter-clockwise from east
    for (true_deg, enu) in [
        (0.0, PI / 2.0),  // north
        (45.0, PI / 4.0), // NE
        (90.0, 0.0),      // east
        (135.0, -PI / 4.0),
        (180.0, -PI / 2.0), // south
        (225.0, -3.0 * PI / 4.0),
        (270.0, PI), // west: the wrap keeps +pi, not -pi
        (315.0, 3.0 * PI / 4.0),
        (360.0, PI / 2.0),
        (-90.0, PI),
        (30.0, PI / 3.0),
        (120.0, -PI / 6.0),
        (210.0, -2.0 * PI / 3.0),
        (300.0, 5.0 * PI / 6.0),
    ] {
        let h = enu_heading_from_true_deg(true_deg).unwrap();
        close(h, enu, 1e-12, "enu heading");
        let back = true_deg_from_enu_heading(h).unwrap();
        let want = true_deg.rem_euclid(360.0);
        close(back, want, 1e-9, "true heading");
        assert!((0.0..360.0).contains(&back));
    }
}

#[test]
fn wrap_pi_range() {
    close(wrap_pi(PI), PI, 0.0, "pi");
    close(wrap_pi(-PI), PI, 0.0, "-pi");
    close(wrap_pi(3.0 * PI), PI, 1e-12, "3pi");
    close(wrap_pi(-0.1), -0.1, 1e-15, "-0.1");
    close(wrap_pi(2.0 * PI + 0.1), 0.1, 1e-12, "2pi+0.1");
    close(wrap_pi(-2.0 * PI - 0.1), -0.1, 1e-12, "-2pi-0.1");
    assert!(wrap_pi(f64::NAN).is_nan());
}

#[test]
fn nav_heading_error_all_quadrants() {
    // Path due north (theta_s = pi/2): a tower heading 10° clockwise (true 10°) is
    // turned right of the path, so its error is -10°.
    let north = NavFrame::new(Enu::new(0.0, 0.0, 0.0), Enu::new(0.0, 40.0, 0.0)).unwrap();
    close(
        north.nav_heading_error(10.0).unwrap(),
        -10f64.to_radians(),
        1e-12,
        "N +10",
    );
    close(
        north.nav_heading_error(350.0).unwrap(),
        10f64.to_radians(),
        1e-12,
        "N -10",
    );
    close(
        north.nav_heading_error(180.0).unwrap(),
        PI,
        1e-12,
        "N reversed",
    );
    // Path due west (theta_s = pi): heading 260° true is 10° left of west.
    let west = NavFrame::new(Enu::new(0.0, 0.0, 0.0), Enu::new(-40.0, 0.0, 0.0)).unwrap();
    close(
        west.nav_heading_error(260.0).unwrap(),
        10f64.to_radians(),
        1e-12,
        "W",
    );
    close(
        west.nav_heading_error(280.0).unwrap(),
        -10f64.to_radians(),
        1e-12,
        "W",
    );
    // Path south-east (theta_s = -pi/4, true 135°).
    let se = NavFrame::new(Enu::new(0.0, 0.0, 0.0), Enu::new(40.0, -40.0, 0.0)).unwrap();
    close(se.nav_heading_error(135.0).unwrap(), 0.0, 1e-12, "SE");
    close(
        se.nav_heading_error(120.0).unwrap(),
        15f64.to_radians(),
        1e-12,
        "SE",
    );
    // Path south-west (theta_s = -3pi/4, true 225°): wrap across +-pi.
    let sw = NavFrame::new(Enu::new(0.0, 0.0, 0.0), Enu::new(-40.0, -40.0, 0.0)).unwrap();
    close(
        sw.nav_heading_error(230.0).unwrap(),
        -5f64.to_radians(),
        1e-12,
        "SW",
    );
    close(
        sw.nav_heading_error(45.0).unwrap(),
        PI,
        1e-12,
        "SW reversed",
    );
    // nav_heading / enu_heading invert each other.
    let h = sw.nav_heading(1.0).unwrap();
    close(sw.enu_heading(h).unwrap(), 1.0, 1e-12, "inverse");
}

#[test]
fn nav_frame_from_lla_path() {
    // Path due east 5 km long; a receiver 2 m north of the midpoint is 2 m left.
    let a = lla(ENU_REF);
    let b = lla([34.0300, 113.9042, 85.0]);
    let (enu, nav) = NavFrame::from_lla(a, b).unwrap();
    // Meridian convergence and ellipsoid curvature make AB not exactly east.
    close(nav.theta_s(), (1.3249f64).atan2(5005.5603), 1e-7, "theta_s");
    close(nav.length(), 5005.5605, 1e-3, "length");
    let mid = enu.lla_from_enu(&nav.from_nav(2500.0, 2.0)).unwrap();
    let (x, y) = nav.to_nav(&enu.enu_from_lla(&mid));
    close(x, 2500.0, 1e-6, "x");
    close(y, 2.0, 1e-6, "y");
}

#[test]
fn heading_at_a_distant_receiver_accounts_for_meridian_convergence() {
    let frame = EnuFrame::new(lla(ENU_REF));
    // At the origin the corrected conversion equals the plain one.
    let h0 = frame.enu_heading_at(&lla(ENU_REF), 30.0).unwrap();
    close(
        h0,
        enu_heading_from_true_deg(30.0).unwrap(),
        1e-12,
        "origin",
    );
    // 5 km east at 34° N, local north is rotated by about dlon*sin(lat) = 0.0303° west
    // in the origin's frame, i.e. a true-north heading there points slightly west of
    // the origin's north: ENU angle larger than pi/2.
    let east = lla([34.0300, 113.9042, 85.0]);
    let h = frame.enu_heading_at(&east, 0.0).unwrap();
    let expect = 0.0542f64.to_radians() * 34.03f64.to_radians().sin();
    close(h - PI / 2.0, expect, 2e-6, "convergence");
}
