//! `wirecal report`: the commissioning report of every recorded session is well-formed
//! (parses as XML, so as HTML too), holds the calibrated profile's numbers, and refers to
//! nothing outside itself; it renders in a headless browser when one is installed.

use std::path::{Path, PathBuf};
use std::process::Command;

use wirecal::profile::Profile;

use crate::common::{repo_path, stderr, stdout, wirecal};

const SESSIONS: [&str; 4] = ["lab-moved", "faults", "crane-new-workpiece", "agri"];

/// A small XML well-formedness check (no XML crate is available offline): one root
/// element, every element closed in order, attributes quoted and not repeated, `&` only in
/// the five XML entities or character references, `<` only in markup.
fn well_formed(text: &str) -> Result<(), String> {
    let b = text.as_bytes();
    let mut i = 0;
    let mut stack: Vec<String> = Vec::new();
    let mut roots = 0;
    let at = |i: usize| {
        format!(
            "byte {i}: …{}…",
            &text[i.saturating_sub(20)..(i + 20).min(text.len())]
        )
    };
    let entity = |i: usize| -> Result<usize, String> {
        let end = text[i..]
            .find(';')
            .ok_or_else(|| format!("{}: & without ;", at(i)))?;
        let name = &text[i + 1..i + end];
        let ok = matches!(name, "amp" | "lt" | "gt" | "quot" | "apos")
            || name
                .strip_prefix("#x")
                .is_some_and(|h| !h.is_empty() && h.chars().all(|c| c.is_ascii_hexdigit()))
            || name
                .strip_prefix('#')
                .is_some_and(|d| !d.is_empty() && d.chars().all(|c| c.is_ascii_digit()));
        if ok {
            Ok(i + end + 1)
        } else {
            Err(format!("{}: unknown entity &{name};", at(i)))
        }
    };
    while i < b.len() {
        match b[i] {
            b'<' if text[i..].starts_with("<!--") => {
                i += text[i..].find("-->").ok_or_else(|| at(i))? + 3;
            }
            b'<' if text[i..].starts_with("<!DOCTYPE") || text[i..].starts_with("<?") => {
                if roots > 0 || !stack.is_empty() {
                    return Err(format!("{}: declaration inside the document", at(i)));
                }
                i += text[i..].find('>').ok_or_else(|| at(i))? + 1;
            }
            b'<' if b.get(i + 1) == Some(&b'/') => {
                let end = text[i..].find('>').ok_or_else(|| at(i))?;
                let name = text[i + 2..i + end].trim();
                match stack.pop() {
                    Some(open) if open == name => {}
                    other => {
                        return Err(format!("{}: </{name}> closes {other:?}", at(i)));
                    }
                }
                i += end + 1;
            }
            b'<' => {
                if stack.is_empty() {
                    roots += 1;
                    if roots > 1 {
                        return Err(format!("{}: a second root element", at(i)));
                    }
                }
                let mut j = i + 1;
                while j < b.len() && !b" \t\n/>".contains(&b[j]) {
                    j += 1;
                }
                let name = text[i + 1..j].to_owned();
                if name.is_empty() || !name.chars().next().unwrap().is_alphabetic() {
                    return Err(format!("{}: bad element name {name:?}", at(i)));
                }
                let mut seen: Vec<String> = Vec::new();
                loop {
                    while j < b.len() && b[j].is_ascii_whitespace() {
                        j += 1;
                    }
                    match b.get(j) {
                        Some(b'>') => {
                            stack.push(name);
                            j += 1;
                            break;
                        }
                        Some(b'/') if b.get(j + 1) == Some(&b'>') => {
                            j += 2;
                            break;
                        }
                        Some(_) => {
                            let start = j;
                            while j < b.len() && !b"= \t\n/>".contains(&b[j]) {
                                j += 1;
                            }
                            let attr = text[start..j].to_owned();
                            if b.get(j) != Some(&b'=') {
                                return Err(format!("{}: attribute {attr} without a value", at(j)));
                            }
                            let q = *b.get(j + 1).ok_or_else(|| at(j))?;
                            if q != b'"' && q != b'\'' {
                                return Err(format!("{}: attribute {attr} not quoted", at(j)));
                            }
                            let close = text[j + 2..]
                                .find(q as char)
                                .ok_or_else(|| format!("{}: unterminated {attr}", at(j)))?;
                            let value = &text[j + 2..j + 2 + close];
                            if value.contains('<') {
                                return Err(format!("{}: < in attribute {attr}", at(j)));
                            }
                            let mut k = 0;
                            while let Some(a) = value[k..].find('&') {
                                k = entity(j + 2 + k + a)? - (j + 2);
                            }
                            if seen.contains(&attr) {
                                return Err(format!("{}: attribute {attr} twice", at(j)));
                            }
                            seen.push(attr);
                            j += 2 + close + 1;
                        }
                        None => return Err(format!("{}: unterminated tag", at(i))),
                    }
                }
                i = j;
            }
            b'&' => i = entity(i)?,
            _ => {
                if stack.is_empty() && !b[i].is_ascii_whitespace() {
                    return Err(format!("{}: text outside the root element", at(i)));
                }
                i += 1;
            }
        }
    }
    match (stack.last(), roots) {
        (Some(open), _) => Err(format!("<{open}> never closed")),
        (None, 0) => Err("no root element".into()),
        _ => Ok(()),
    }
}

#[test]
fn the_well_formedness_check_catches_what_it_should() {
    assert!(well_formed("<!DOCTYPE html>\n<a x=\"1\"><b/>t &amp; &#160;</a>\n").is_ok());
    for bad in [
        "<a><b></a></b>",
        "<a>",
        "<a x=1></a>",
        "<a x=\"1\" x=\"2\"></a>",
        "<a>&nbsp;</a>",
        "<a>AT&T</a>",
        "<a></a><b></b>",
        "<a y=\"<\"></a>",
        "text<a></a>",
    ] {
        assert!(well_formed(bad).is_err(), "{bad} passed");
    }
}

/// What would make the report fetch something or run code.
fn external_references(html: &str) -> Vec<String> {
    let lower = html.to_lowercase();
    let mut found = Vec::new();
    for needle in [
        "<script",
        "<link",
        "<img",
        "<iframe",
        "<object",
        "<embed",
        "src=",
        "href=",
        "url(",
        "@import",
        "@font-face",
        "javascript:",
        "xlink:",
    ] {
        if lower.contains(needle) {
            found.push(needle.to_owned());
        }
    }
    // Namespace names are identifiers, not fetched; any other address would be.
    let stripped = lower
        .replace("xmlns=\"http://www.w3.org/1999/xhtml\"", "")
        .replace("xmlns=\"http://www.w3.org/2000/svg\"", "");
    for scheme in ["http://", "https://", "file:", "ftp://", "data:"] {
        if stripped.contains(scheme) {
            found.push(scheme.to_owned());
        }
    }
    found
}

#[test]
fn the_reference_check_catches_a_fetch() {
    assert!(external_references("<p>fine</p>").is_empty());
    assert_eq!(external_references("<img src=\"a.png\"/>").len(), 2);
    assert_eq!(
        external_references("<style>@import url(x)</style>").len(),
        2
    );
    assert_eq!(
        external_references("<svg xmlns=\"http://www.w3.org/2000/svg\"></svg>").len(),
        0
    );
    assert!(!external_references("<a>https://example.org</a>").is_empty());
}

fn report(args: &[&str]) -> String {
    let o = wirecal(args);
    assert!(o.status.success(), "wirecal {args:?}: {}", stderr(&o));
    assert!(stdout(&o).starts_with("wrote "), "{}", stdout(&o));
    let out = args[args.iter().position(|a| *a == "--out").unwrap() + 1];
    std::fs::read_to_string(out).expect("report written")
}

/// Every free parameter of the calibrated profile (those with a 1σ) appears with its
/// estimate to the micrometre, and its 1σ in mm.
fn assert_holds_numbers(html: &str, profile: &Profile, what: &str) {
    let mut checked = 0;
    for (w, wire) in profile.robot.wires.iter().enumerate() {
        let e = &profile.estimated[w];
        let mut expect = |name: String, value: f64, sigma: f64| {
            let row = format!("<td class=\"l\">{name}</td>");
            let at = html
                .find(&row)
                .unwrap_or_else(|| panic!("{what}: no parameter row {name}"));
            let tail = &html[at..at + html[at..].find("</tr>").unwrap()];
            assert!(
                tail.contains(&format!("<td>{value:.6}</td>")),
                "{what}: {name} = {value:.6} not in {tail}"
            );
            assert!(
                tail.contains(&format!("<td>{:.2} mm</td>", sigma * 1e3)),
                "{what}: {name} ±{:.2} mm not in {tail}",
                sigma * 1e3
            );
            checked += 1;
        };
        if let Some(s) = e.anchor {
            for (k, c) in ["x", "y", "z"].iter().enumerate() {
                expect(format!("{}.anchor.{c}", wire.name), wire.anchor[k], s[k]);
            }
        }
        if let Some(s) = e.attachment {
            for (k, c) in ["x", "y", "z"].iter().enumerate() {
                expect(
                    format!("{}.attachment.{c}", wire.name),
                    wire.attachment[k],
                    s[k],
                );
            }
        }
        if let Some(s) = e.offset {
            expect(format!("{}.offset", wire.name), wire.offset, s);
        }
    }
    assert!(checked >= 7, "{what}: only {checked} parameters checked");
}

fn check_report(html: &str, what: &str) {
    well_formed(html).unwrap_or_else(|e| panic!("{what}: not well-formed: {e}"));
    assert_eq!(
        external_references(html),
        Vec::<String>::new(),
        "{what}: refers outside itself"
    );
    for section in [
        "Top view (x–y)",
        "Side view (x–z)",
        "RMS reading residual per wire and stage",
        "Parameters</h2>",
        "Controllers</h2>",
        "@page { size: A4",
    ] {
        assert!(html.contains(section), "{what}: no {section}");
    }
}

#[test]
fn every_recorded_session_reports_its_profile() {
    let dir = tempfile::tempdir().unwrap();
    for name in SESSIONS {
        let session = repo_path(&format!("fixtures/sessions/{name}.jsonl"));
        let out = dir.path().join(format!("{name}.html"));
        let html = report(&[
            "report",
            session.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        check_report(&html, name);
        let expected = Profile::load(&repo_path(&format!(
            "fixtures/sessions/{name}.expected.yaml"
        )))
        .unwrap();
        assert_holds_numbers(&html, &expected, name);
        // The session's details: per-pose residuals, the fit, predicted against achieved.
        for part in [
            "Largest reading residual per pose",
            "Scaled singular values",
            "Predicted and achieved accuracy",
            "<b>Fit:</b>",
            "residual per pose</title>",
        ] {
            assert!(html.contains(part), "{name}: no {part}");
        }
        let sha = expected.provenance.as_ref().unwrap().session_sha256.clone();
        if let Some(sha) = sha {
            assert!(html.contains(&sha), "{name}: no session SHA-256 {sha}");
        }
        // The estimated noise, as the calibrated profile records it.
        assert!(
            html.contains("<b>Noise</b> (estimated from the residuals"),
            "{name}: no noise section"
        );
        let li = html
            .split("<li>cable readings")
            .nth(1)
            .unwrap_or_else(|| panic!("{name}: no reading noise line"));
        let text = li
            .split("estimated ")
            .nth(1)
            .and_then(|t| t.split(' ').next())
            .unwrap_or_else(|| panic!("{name}: no estimated reading σ in {li:.120}"));
        let shown: f64 = text.parse().unwrap();
        // Shown to its uncertainty's first digit: within half of the last digit shown.
        let decimals = text.split('.').nth(1).map_or(0, str::len) as i32;
        let recorded = expected
            .estimated_length_sigma()
            .expect("the profile's noise")[0]
            * 1e3;
        assert!(
            (shown - recorded).abs() <= 0.5001 * 10f64.powi(-decimals),
            "{name}: reading σ {text} mm in the report, {recorded} mm in the profile"
        );
    }
}

#[test]
fn the_faults_report_marks_the_set_aside_pose() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("faults.html");
    let session = repo_path("fixtures/sessions/faults.jsonl");
    let html = report(&[
        "report",
        session.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let expected = Profile::load(&repo_path("fixtures/sessions/faults.expected.yaml")).unwrap();
    let set_aside: Vec<String> = expected
        .calibration
        .as_ref()
        .unwrap()
        .excluded
        .iter()
        .filter(|e| e.contains("set aside"))
        .map(|e| e.split(':').next().unwrap().to_owned())
        .collect();
    assert!(
        !set_aside.is_empty(),
        "the faults session sets a pose aside"
    );
    for id in set_aside {
        assert!(
            html.contains(&format!("{id}: external set aside")),
            "{id} not marked in the scatter"
        );
    }
}

#[test]
fn a_profile_reports_with_its_session_and_against_the_previous() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("r.html");
    let profile = repo_path("fixtures/sessions/lab-moved.expected.yaml");
    let html = report(&[
        "report",
        profile.to_str().unwrap(),
        "--previous",
        repo_path("profiles/lab-8x4m.yaml").to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    check_report(&html, "lab-moved profile");
    let p = Profile::load(&profile).unwrap();
    assert_holds_numbers(&html, &p, "lab-moved profile");
    assert!(html.contains("Against the previous profile"));
    // w6 was re-homed by 35 cm: its offset change is in the diff, significant.
    let row = "<td class=\"l\">w6</td><td class=\"l\">offset</td>";
    let at = html.find(row).expect("w6 offset in the diff");
    let tail = &html[at..at + html[at..].find("</tr>").unwrap()];
    assert!(
        tail.contains("<b>yes</b>"),
        "w6 offset not significant: {tail}"
    );
    // The creation time is the profile's.
    assert!(html.contains(&p.provenance.as_ref().unwrap().created));
}

#[test]
fn a_profile_without_its_session_says_what_it_leaves_out() {
    // Run from a directory where the profile's relative samples path does not resolve.
    let dir = tempfile::tempdir().unwrap();
    let profile = repo_path("fixtures/sessions/crane-new-workpiece.expected.yaml");
    let out = dir.path().join("r.html");
    let o = Command::new(env!("CARGO_BIN_EXE_wirecal"))
        .current_dir(dir.path())
        .args(["report", profile.to_str().unwrap(), "--out", "r.html"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let html = std::fs::read_to_string(&out).unwrap();
    check_report(&html, "crane profile alone");
    assert!(
        html.contains("are not at hand"),
        "no note on what is left out"
    );
    let p = Profile::load(&profile).unwrap();
    assert_holds_numbers(&html, &p, "crane profile alone");
}

#[test]
fn bad_inputs_are_refused_naming_them() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("r.html");
    let out_s = out.to_str().unwrap();
    // A nominal profile has nothing calibrated to report.
    let o = wirecal(&["report", &crate::common::lab(), "--out", out_s]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("not a calibrated profile"),
        "{}",
        stderr(&o)
    );
    assert!(!out.exists());
    // An existing --out only with --force.
    std::fs::write(&out, "keep").unwrap();
    let session = repo_path("fixtures/sessions/lab-moved.jsonl");
    let o = wirecal(&["report", session.to_str().unwrap(), "--out", out_s]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--out"), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(&out).unwrap(), "keep");
    // Not a file at all.
    std::fs::remove_file(&out).unwrap();
    let o = wirecal(&["report", "/nonexistent/s.jsonl", "--out", out_s]);
    assert_eq!(o.status.code(), Some(2));
    assert!(
        stderr(&o).contains("/nonexistent/s.jsonl"),
        "{}",
        stderr(&o)
    );
    // A device is refused at once, not read.
    let o = wirecal(&["report", "/dev/null", "--out", out_s]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("not a regular file"), "{}", stderr(&o));
    // A journal of a session that never calibrated has nothing to report.
    let empty = dir.path().join("empty.jsonl");
    std::fs::write(
        &empty,
        "{\"t\":0.0,\"kind\":\"action\",\"text\":\"wizard.label x\"}\n",
    )
    .unwrap();
    let o = wirecal(&["report", empty.to_str().unwrap(), "--out", out_s]);
    assert_eq!(o.status.code(), Some(2), "{}", stderr(&o));
    assert!(!out.exists());
}

#[test]
fn the_export_step_writes_the_report_beside_the_profile() {
    // `wirecal replay` runs the wizard's export step as the session did.
    let dir = tempfile::tempdir().unwrap();
    let session = repo_path("fixtures/sessions/lab-moved.jsonl");
    let o = wirecal(&[
        "replay",
        session.to_str().unwrap(),
        "--out",
        dir.path().to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let robot = dir.path().join("lab-8x4m");
    let profile = std::fs::read_dir(&robot)
        .unwrap()
        .map(|e| e.unwrap().path())
        .find(|p| p.extension().is_some_and(|x| x == "yaml"))
        .expect("profile written");
    let html = std::fs::read_to_string(profile.with_extension("html")).expect("report beside");
    check_report(&html, "export step");
    let written = Profile::load(&profile).unwrap();
    assert_holds_numbers(&html, &written, "export step");
    assert!(html.contains(&format!("profile written: {}", profile.display())));
    assert!(html.contains(&written.provenance.as_ref().unwrap().created));
}

fn browser() -> Option<PathBuf> {
    ["chromium", "chromium-browser", "google-chrome"]
        .iter()
        .find_map(|name| {
            std::env::var_os("PATH").and_then(|paths| {
                std::env::split_paths(&paths)
                    .map(|d| d.join(name))
                    .find(|p| p.is_file())
            })
        })
}

fn png_size(path: &Path) -> Option<(u32, u32)> {
    let b = std::fs::read(path).ok()?;
    if b.len() < 24 || &b[..8] != b"\x89PNG\r\n\x1a\n" {
        return None;
    }
    let be = |i: usize| u32::from_be_bytes([b[i], b[i + 1], b[i + 2], b[i + 3]]);
    Some((be(16), be(20)))
}

#[test]
fn the_report_renders_in_a_headless_browser() {
    let Some(chromium) = browser() else {
        eprintln!(
            "skipped: no chromium (or chromium-browser, google-chrome) on PATH to render the report"
        );
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let html = dir.path().join("lab-moved.html");
    let session = repo_path("fixtures/sessions/lab-moved.jsonl");
    report(&[
        "report",
        session.to_str().unwrap(),
        "--out",
        html.to_str().unwrap(),
    ]);
    let png = dir.path().join("shot.png");
    // No network: anything the page tried to fetch would fail, not hang.
    let o = Command::new(&chromium)
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--no-first-run",
            "--proxy-server=127.0.0.1:9",
            "--window-size=794,1123",
            &format!("--screenshot={}", png.display()),
            &format!("file://{}", html.display()),
        ])
        .output()
        .unwrap();
    let size = png_size(&png);
    assert_eq!(
        size,
        Some((794, 1123)),
        "no screenshot from {}: {}",
        chromium.display(),
        stderr(&o)
    );
    // A blank page compresses to almost nothing; the report's tables and figures do not.
    let bytes = std::fs::metadata(&png).unwrap().len();
    assert!(bytes > 20_000, "screenshot only {bytes} bytes: blank?");
}
