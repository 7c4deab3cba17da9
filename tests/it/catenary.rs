//! The sagging cable (DESIGN.md §7): Irvine's elastic catenary against an independent chain
//! of short elastic links, its derivatives against central differences, its reduction to the
//! straight model as the cable's weight vanishes, and its typed failures.

use nalgebra::{Rotation3, Unit, Vector3, Vector6};
use wirecal::model::{
    CatenaryError, KinematicsError, Pose, Wire, reading_length, sagging_state, wire_kinematics,
    wire_reading,
};

use crate::common::{Rng, random_geometry, shipped_profile};

/// 8 mm steel rope (the figures).
const STEEL_MASS: f64 = 0.25;
const STEEL_EA: f64 = 4e6;
const G: Vector3<f64> = Vector3::new(0.0, 0.0, -9.81);

fn steel(mut w: Wire) -> Wire {
    w.mass_per_length = STEEL_MASS;
    w.stiffness = Some(STEEL_EA);
    w
}

/// March a chain of `links` straight elastic links of equal unstretched length from `start`
/// with tension vector `force` (towards the platform): each link carries the tension at its
/// middle (the weight of the cable before it taken off), stretched by Hooke's law. Returns
/// the nodes.
fn chain(
    start: Vector3<f64>,
    force: Vector3<f64>,
    unstretched: f64,
    weight_per_length: Vector3<f64>,
    ea: f64,
    links: usize,
) -> Vec<Vector3<f64>> {
    let step = unstretched / links as f64;
    let mut nodes = Vec::with_capacity(links + 1);
    let mut p = start;
    nodes.push(p);
    for k in 0..links {
        let f = force - weight_per_length * ((k as f64 + 0.5) * step);
        let t = f.norm();
        p += f / t * (step * (1.0 + t / ea));
        nodes.push(p);
    }
    nodes
}

fn distance_to_line(p: &Vector3<f64>, a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    let d = (b - a).normalize();
    (p - a - d * d.dot(&(p - a))).norm()
}

/// The agricultural robot's spans of about 70 m, upper (pulley at the top) and lower (at the
/// foot) wires, at winch tensions from 1 to 5 kN.
#[test]
fn catenary_matches_a_chain_of_short_elastic_links_on_a_70_m_span() {
    let profile = shipped_profile("agri-8x100m");
    let pose = Pose::new(Vector3::new(0.0, 0.0, 12.5), Vector3::new(0.0, 0.0, 0.1));
    for (i, wire) in profile.robot.wires.iter().enumerate().take(8) {
        let wire = steel(wire.clone());
        let b = pose.transform_point(&wire.attachment);
        let chord = (b - wire.anchor).norm();
        assert!((65.0..75.0).contains(&chord), "w{i}: span {chord}");
        for t in [1000.0, 2500.0, 5000.0] {
            let s = sagging_state(&wire, &b, t, &G).unwrap();
            let tag = format!("{} at {t} N", wire.name);
            // The departure point is on the pulley circle and the cable leaves it
            // tangentially with the winch tension, in the plane of the axis and B.
            let e = wire.axis.as_ref();
            let u = b - wire.anchor;
            let u_hat = (u - e * e.dot(&u)).normalize();
            let centre = wire.anchor + u_hat * wire.radius;
            let f0 = s.departure_force();
            assert!(
                ((s.departure - centre).norm() - wire.radius).abs() < 1e-12,
                "{tag}"
            );
            assert!((s.departure - centre).dot(&f0).abs() < 1e-9 * t, "{tag}");
            assert!((f0.norm() - t).abs() < 1e-9 * t, "{tag}");
            assert!(e.cross(&u_hat).dot(&f0).abs() < 1e-9 * t, "{tag}");
            let nodes = chain(
                s.departure,
                f0,
                s.unstretched_span,
                G * STEEL_MASS,
                STEEL_EA,
                20_000,
            );
            let end = nodes.last().unwrap();
            assert!(
                (end - b).norm() < 1e-6,
                "{tag}: the chain ends {:.3e} m from the platform point",
                (end - b).norm()
            );
            let chain_sag = nodes
                .iter()
                .map(|p| distance_to_line(p, &s.departure, &b))
                .fold(0.0, f64::max);
            assert!(
                (chain_sag - s.sag).abs() < 1e-6,
                "{tag}: sag {} vs chain {chain_sag}",
                s.sag
            );
            // The platform feels the tension of the last link, towards the pulley.
            let last = f0 - G * STEEL_MASS * s.unstretched_span;
            assert!((s.platform_force + last).norm() < 1e-9 * t, "{tag}");
            // The winch reads unstretched cable: the arc at the winch tension, and the span.
            let arc = wire.radius * s.wrap / (1.0 + t / STEEL_EA);
            assert!((s.length - arc - s.unstretched_span).abs() < 1e-12, "{tag}");
            // Sag of a steel span at these tensions: decimetres to metres (the issue's
            // independent figures: 0.56–0.71 m typically, up to 3 m).
            assert!(s.sag > 0.05 && s.sag < 3.5, "{tag}: sag {}", s.sag);
        }
    }
}

fn central(f: impl Fn(f64) -> f64, h: f64) -> f64 {
    (f(h) - f(-h)) / (2.0 * h)
}

fn assert_close(analytic: f64, numeric: f64, what: &str) {
    let err = (analytic - numeric).abs();
    assert!(
        err < 1e-7 || err < 1e-5 * numeric.abs().max(analytic.abs()),
        "{what}: analytic {analytic:e} vs finite difference {numeric:e} (error {err:e})"
    );
}

/// Random wires with tilted axes (so the gravity terms of the derivatives are exercised),
/// steel rope, tensions of a few kN.
#[test]
fn sagging_reading_derivatives_match_central_differences() {
    let mut rng = Rng::new(14);
    let gravity = Vector3::new(0.3, -0.2, -9.8);
    let h = 1e-5;
    let mut checked = 0;
    for trial in 0..200 {
        let (w, pose) = random_geometry(&mut rng, trial % 7 == 0);
        let w = steel(w);
        let t = rng.range(800.0, 5000.0);
        let m = |w: &Wire, pose: &Pose, t: f64| reading_length(w, pose, Some(t), &gravity);
        let Ok(r) = wire_reading(&w, &pose, Some(t), &gravity) else {
            continue;
        };
        checked += 1;
        let tag = format!("trial {trial}");
        let s = &r.sensitivity;
        for i in 0..6 {
            let num = central(
                |x| {
                    let mut d = Vector6::zeros();
                    d[i] = x;
                    m(&w, &pose.perturbed(&d), t).unwrap()
                },
                h,
            );
            assert_close(s.pose[i], num, &format!("{tag}: ∂m/∂pose[{i}]"));
        }
        for i in 0..3 {
            let num = central(
                |x| {
                    let mut v = w.clone();
                    v.anchor[i] += x;
                    m(&v, &pose, t).unwrap()
                },
                h,
            );
            assert_close(s.anchor[i], num, &format!("{tag}: ∂m/∂anchor[{i}]"));
            let num = central(
                |x| {
                    let mut v = w.clone();
                    v.attachment[i] += x;
                    m(&v, &pose, t).unwrap()
                },
                h,
            );
            assert_close(s.attachment[i], num, &format!("{tag}: ∂m/∂attachment[{i}]"));
        }
        let (k1, k2) = w.axis_frame();
        for (i, k) in [k1, k2].iter().enumerate() {
            let num = central(
                |x| {
                    let mut v = w.clone();
                    v.axis = Unit::new_normalize(Rotation3::new(k * x) * w.axis.as_ref());
                    m(&v, &pose, t).unwrap()
                },
                h,
            );
            assert_close(s.tilt[i], num, &format!("{tag}: ∂m/∂tilt[{i}]"));
        }
        if w.radius > 0.0 {
            let num = central(
                |x| {
                    let mut v = w.clone();
                    v.radius += x;
                    m(&v, &pose, t).unwrap()
                },
                h,
            );
            assert_close(s.radius, num, &format!("{tag}: ∂m/∂radius"));
        }
        // ∂m/∂T is of order L/EA + sag/T, 10⁻⁵ m/N: relative tolerance only.
        let num = central(|x| m(&w, &pose, t + x).unwrap(), 1.0);
        assert!(
            (r.tension - num).abs() < 1e-4 * num.abs() + 1e-11,
            "{tag}: ∂m/∂T analytic {:e} vs finite difference {num:e}",
            r.tension
        );
        assert_eq!(s.offset, 1.0);
    }
    assert!(checked > 150, "only {checked} of 200 geometries solved");
}

/// As the cable's weight vanishes the reading is the straight model's unstretched length
/// `(rδ + l)/(1 + T/EA)` and its derivatives the straight ones over `1 + T/EA`, for any axis.
#[test]
fn sagging_model_reduces_to_the_straight_one_as_the_weight_vanishes() {
    let mut rng = Rng::new(15);
    let gravity = Vector3::new(0.3, -0.2, -9.8);
    for _ in 0..100 {
        let (mut w, pose) = random_geometry(&mut rng, false);
        w.stiffness = Some(STEEL_EA);
        w.mass_per_length = 1e-12;
        let t = rng.range(100.0, 5000.0);
        let k = wire_kinematics(&w, &pose).unwrap();
        let stretch = 1.0 + t / STEEL_EA;
        let r = wire_reading(&w, &pose, Some(t), &gravity).unwrap();
        assert!(
            (r.length - k.state.length / stretch).abs() < 1e-9,
            "{} vs {}",
            r.length,
            k.state.length / stretch
        );
        let mut straight = w.clone();
        straight.mass_per_length = 0.0;
        let s = wire_reading(&straight, &pose, Some(t), &gravity).unwrap();
        // The straight model reads geometric length (its readings are mapped before).
        assert_eq!(s.length, k.state.length);
        for i in 0..6 {
            assert!((r.sensitivity.pose[i] - s.sensitivity.pose[i] / stretch).abs() < 1e-7);
        }
        assert!((r.sensitivity.radius - s.sensitivity.radius / stretch).abs() < 1e-7);
        for i in 0..2 {
            assert!((r.sensitivity.tilt[i] - s.sensitivity.tilt[i] / stretch).abs() < 1e-6);
        }
    }
}

/// No NaN, ever: a tension that cannot hold the cable's weight, a slack cable and a missing
/// tension are typed errors naming the wire.
#[test]
fn sagging_span_without_a_solution_is_a_typed_error() {
    let profile = shipped_profile("agri-8x100m");
    // w5 has its pulley at the foot: 70 m of rope rising to the platform weighs ~170 N.
    let wire = steel(profile.robot.wires[4].clone());
    let pose = Pose::new(Vector3::new(0.0, 0.0, 12.5), Vector3::zeros());
    let b = pose.transform_point(&wire.attachment);
    assert!(matches!(
        sagging_state(&wire, &b, 5.0, &G),
        Err(CatenaryError::NoSolution { .. })
    ));
    assert!(matches!(
        sagging_state(&wire, &b, 0.0, &G),
        Err(CatenaryError::Slack(_))
    ));
    assert!(matches!(
        sagging_state(&wire, &b, f64::NAN, &G),
        Err(CatenaryError::Slack(_))
    ));
    let err = reading_length(&wire, &pose, None, &G).unwrap_err();
    assert!(matches!(err, KinematicsError::Sagging { .. }));
    assert!(err.to_string().contains(&wire.name), "{err}");
    // Every tension from nothing to the limit: a solution with finite figures, or an error.
    for k in 1..=500 {
        let t = k as f64 * 10.0;
        if let Ok(s) = sagging_state(&wire, &b, t, &G) {
            assert!(s.length.is_finite() && s.sag.is_finite() && s.wrap.is_finite());
            assert!(s.platform_force.iter().all(|v| v.is_finite()));
        }
    }
}

/// The agricultural robot with steel rope on every wire, held at 1–5 kN.
fn steel_agri() -> wirecal::profile::Profile {
    let mut p = shipped_profile("agri-8x100m");
    for w in &mut p.robot.wires {
        *w = steel(w.clone());
        w.tension.min = 1000.0;
    }
    p
}

/// With sagging cables the platform is held by the spans' end forces: each span's pull at
/// the winch tensions found, summed with the weight, leaves no net wrench; the winch
/// tensions lie in their limits and differ from the platform's by the span's weight share.
#[test]
fn sagging_statics_hold_the_platform_with_the_spans_end_forces() {
    use wirecal::model::statics::{platform_wrench, sagging_distribution};
    let p = steel_agri();
    let r = &p.robot;
    let mut rng = Rng::new(16);
    let mut held = 0;
    for _ in 0..20 {
        let pose = rng.pose(
            Vector3::new(0.0, 0.0, 11.5),
            Vector3::new(5.0, 5.0, 1.5),
            0.02,
        );
        let wrench = platform_wrench(r, &pose, None);
        // Some poses are outside the wrench-feasible workspace at 1–5 kN.
        // Some poses are outside the wrench-feasible workspace at 1–5 kN.
        let limits: Vec<_> = r.wires.iter().map(|w| w.tension).collect();
        let Ok(d) = sagging_distribution(r, &pose, &wrench, &limits) else {
            continue;
        };
        held += 1;
        let mut force = Vector3::new(wrench[0], wrench[1], wrench[2]);
        let mut moment = Vector3::new(wrench[3], wrench[4], wrench[5]);
        for (i, w) in r.wires.iter().enumerate() {
            assert!(d.winch[i] >= w.tension.min - 1e-6 && d.winch[i] <= w.tension.max + 1e-6);
            let b = pose.transform_point(&w.attachment);
            let s = sagging_state(w, &b, d.winch[i], &r.platform.gravity).unwrap();
            assert!((s.platform_tension() - d.platform[i]).abs() < 1e-6 * d.winch[i]);
            // A span of about 70 m of 2.45 N/m rope: the ends differ by less than its weight.
            assert!((d.winch[i] - d.platform[i]).abs() < 0.25 * 9.81 * 80.0);
            force += s.platform_force;
            moment += (b - pose.position).cross(&s.platform_force);
        }
        assert!(force.norm() < 1e-6 * 5000.0, "net force {force}");
        assert!(moment.norm() < 1e-5 * 5000.0, "net moment {moment}");
    }
    assert!(held >= 15, "only {held} of 20 poses held");
}

/// `ik --tensions` reports the sagging span's unstretched length and sag; `tension` the
/// tensions at the winch and at the platform.
#[test]
fn ik_and_tension_commands_report_sag() {
    use crate::common::{stdout, wirecal};
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("steel.yaml");
    let p = steel_agri();
    p.save(&path).unwrap();
    let profile = path.to_str().unwrap();
    let pose = "0 0 12.5 0 0 0";
    let o = wirecal(&[
        "ik",
        "--profile",
        profile,
        "--pose",
        pose,
        "--tensions",
        "2500,2500,2500,2500,2500,2500,2500,2500",
        "--json",
    ]);
    assert!(o.status.success());
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let w1 = &v["wires"][0];
    let b = Pose::from_array([0.0, 0.0, 12.5, 0.0, 0.0, 0.0])
        .transform_point(&p.robot.wires[0].attachment);
    let s = sagging_state(&p.robot.wires[0], &b, 2500.0, &G).unwrap();
    assert_eq!(w1["unstretched_length"].as_f64().unwrap(), s.length);
    assert_eq!(w1["sag"].as_f64().unwrap(), s.sag);
    // 14 mm more cable than the straight-plus-stretch model.
    let straight = w1["length"].as_f64().unwrap() / (1.0 + 2500.0 / STEEL_EA);
    let more = s.length - straight;
    assert!((0.005..0.03).contains(&more), "{more}");
    let o = wirecal(&["tension", "--profile", profile, "--pose", pose, "--json"]);
    assert!(o.status.success());
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    let winch: Vec<f64> = serde_json::from_value(v["tensions"].clone()).unwrap();
    let platform: Vec<f64> = serde_json::from_value(v["platform_tensions"].clone()).unwrap();
    // Upper wires carry the span's weight up to the pulley, lower ones let it down.
    assert!(
        winch[0] > platform[0] && winch[4] < platform[4],
        "{winch:?} {platform:?}"
    );
}

/// `mass_per_length` is read, validated and written back: a negative or absurd value is
/// bad input naming the field and line; a saved profile keeps it.
#[test]
fn mass_per_length_is_validated_and_round_trips() {
    use crate::common::{stderr, wirecal};
    let dir = tempfile::tempdir().unwrap();
    let p = steel_agri();
    let good = dir.path().join("steel.yaml");
    p.save(&good).unwrap();
    let back = wirecal::profile::Profile::load(&good).unwrap();
    assert!(
        back.robot
            .wires
            .iter()
            .all(|w| w.mass_per_length == STEEL_MASS)
    );
    let text = std::fs::read_to_string(&good).unwrap();
    for (value, says) in [
        ("-0.25", "must not be negative"),
        ("2e6", "beyond any robot"),
    ] {
        let bad = dir.path().join("bad.yaml");
        std::fs::write(
            &bad,
            text.replacen(
                "mass_per_length: 0.25",
                &format!("mass_per_length: {value}"),
                1,
            ),
        )
        .unwrap();
        let o = wirecal(&["check", bad.to_str().unwrap()]);
        assert_eq!(o.status.code(), Some(2));
        let e = stderr(&o);
        assert!(
            e.contains("wires[0].mass_per_length") && e.contains(says),
            "{e}"
        );
    }
}
