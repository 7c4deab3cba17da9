//! Issue 12, "nothing lost": a crash-cut journal resumes keeping every complete record (the
//! cut bytes kept beside it) and every reader says what it skipped; journal names are
//! unique; the journal's verdict on its samples is one for replay, resume and calibrate;
//! outputs are regular files or nothing, never an input, never replaced without --force;
//! replay reads only regular files a journal names; scripts end at the wizard's refusal.

use crate::common::{stderr, stdout, wirecal};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use wirecal::session::journal::{Entry, Journal, read_journal};
use wirecal::wizard::resume;

const FIXTURE: &str = "fixtures/sessions/lab-moved.jsonl";
const PROFILE: &str = "profiles/lab-8x4m.yaml";

fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("wirecal-lost-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn mkfifo(path: &Path) {
    let o = Command::new("mkfifo").arg(path).output().expect("mkfifo");
    assert!(o.status.success());
}

/// The fixture's lines, each with its line feed.
fn fixture_lines() -> Vec<String> {
    std::fs::read_to_string(FIXTURE)
        .unwrap()
        .split_inclusive('\n')
        .map(str::to_owned)
        .collect()
}

/// How a crash leaves a journal: its bytes, how many complete records they hold, and the
/// bytes a resume must set aside.
struct Crash {
    name: &'static str,
    bytes: Vec<u8>,
    complete: usize,
    cut: Vec<u8>,
    /// The session's calibration (the last lines) survived: `replay` can run it.
    replayable: bool,
}

fn crashes() -> Vec<Crash> {
    let lines = fixture_lines();
    let whole: Vec<u8> = lines.concat().into_bytes();
    let n = lines.len();
    let before = |k: usize| lines[..k].concat().into_bytes();
    let half = |k: usize| lines[k].as_bytes()[..lines[k].len() / 2].to_vec();
    let last_sample = lines
        .iter()
        .rposition(|l| l.contains("\"kind\":\"sample\""))
        .unwrap();
    let nul = vec![0u8; 4096];
    let join = |a: &[u8], b: &[u8]| [a, b].concat();
    vec![
        Crash {
            name: "mid-line",
            bytes: join(&before(n - 1), &half(n - 1)),
            complete: n - 1,
            cut: half(n - 1),
            replayable: true,
        },
        Crash {
            name: "mid-sample",
            bytes: join(&before(last_sample), &half(last_sample)),
            complete: last_sample,
            cut: half(last_sample),
            replayable: false,
        },
        Crash {
            name: "mid-line-then-nul",
            bytes: join(&join(&before(n - 1), &half(n - 1)), &nul),
            complete: n - 1,
            cut: join(&half(n - 1), &nul),
            replayable: true,
        },
        Crash {
            name: "nul-padding",
            bytes: join(&whole, &nul),
            complete: n,
            cut: nul.clone(),
            replayable: true,
        },
        Crash {
            name: "no-final-newline",
            bytes: whole[..whole.len() - 1].to_vec(),
            complete: n,
            cut: Vec::new(),
            replayable: true,
        },
    ]
}

#[test]
fn a_crash_cut_journal_resumes_keeping_every_record_and_the_cut_bytes() {
    let dir = scratch("resume");
    let original = read_journal(Path::new(FIXTURE)).unwrap().records;
    for crash in crashes() {
        let path = dir.join(format!("{}.jsonl", crash.name));
        std::fs::write(&path, &crash.bytes).unwrap();

        // Every reader that skips the cut line says so, naming the file and the offset.
        let contents = read_journal(&path).unwrap();
        assert_eq!(contents.records.len(), crash.complete, "{}", crash.name);
        match contents.cut_warning(&path) {
            Some(w) => {
                let offset = crash.bytes.len() - crash.cut.len();
                assert!(
                    w.contains(s(&path)) && w.contains(&format!("byte {offset}")),
                    "{w}"
                );
            }
            None => assert!(crash.cut.is_empty(), "{}", crash.name),
        }
        if !crash.cut.is_empty() {
            let o = wirecal(&[
                "calibrate",
                "--samples",
                s(&path),
                "--out",
                s(&dir.join("unresumed.yaml")),
                "--force",
            ]);
            assert_eq!(o.status.code(), Some(0), "{}: {}", crash.name, stderr(&o));
            assert!(
                stderr(&o).contains("warning") && stderr(&o).contains("cut short"),
                "{}: {}",
                crash.name,
                stderr(&o)
            );
        }

        let resumed = Journal::resume(&path).unwrap();
        let side = resumed.set_aside.clone();
        let mut journal = resumed.journal;
        journal.record_action("resumed after the crash").unwrap();
        drop(journal);
        match &side {
            Some(side) => {
                assert_eq!(
                    side.file_name().unwrap().to_str().unwrap(),
                    format!("{}.jsonl.cut-1", crash.name)
                );
                assert_eq!(std::fs::read(side).unwrap(), crash.cut, "{}", crash.name);
            }
            None => assert!(crash.cut.is_empty(), "{}", crash.name),
        }
        // Every complete record, unchanged, then the new session's records on lines of
        // their own; nothing left for a reader to skip.
        let after = read_journal(&path).unwrap();
        assert!(after.cut.is_none(), "{}", crash.name);
        assert_eq!(after.records.len(), crash.complete + 2, "{}", crash.name);
        for (k, (line, record)) in after.records[..crash.complete].iter().enumerate() {
            assert_eq!(*line, original[k].0);
            assert_eq!(*record, original[k].1, "{}: record {k}", crash.name);
        }
        assert!(matches!(
            after.records[crash.complete].1.entry,
            Entry::Session { .. }
        ));
        let kept = &std::fs::read(&path).unwrap()[..crash.bytes.len() - crash.cut.len()];
        assert!(crash.bytes.starts_with(kept), "{}", crash.name);

        // calibrate and replay read the resumed journal, without a warning.
        let o = wirecal(&[
            "calibrate",
            "--samples",
            s(&path),
            "--out",
            s(&dir.join(format!("{}.yaml", crash.name))),
        ]);
        assert_eq!(o.status.code(), Some(0), "{}: {}", crash.name, stderr(&o));
        assert!(!stderr(&o).contains("cut short"), "{}", stderr(&o));
        if crash.replayable {
            let out = dir.join(format!("{}-out", crash.name));
            let o = wirecal(&["replay", s(&path), "--out", s(&out)]);
            assert_eq!(o.status.code(), Some(0), "{}: {}", crash.name, stderr(&o));
        }
        // A second crash and resume keeps its cut bytes in the next side file.
        if !crash.cut.is_empty() {
            let mut bytes = std::fs::read(&path).unwrap();
            bytes.extend_from_slice(b"{\"t\":1.0,\"kind\":\"act");
            std::fs::write(&path, &bytes).unwrap();
            let again = Journal::resume(&path).unwrap();
            let second = again.set_aside.unwrap();
            assert!(s(&second).ends_with(".cut-2"), "{}", second.display());
            assert_eq!(
                std::fs::read(&second).unwrap(),
                b"{\"t\":1.0,\"kind\":\"act"
            );
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn replay_says_it_skipped_a_cut_last_line() {
    let dir = scratch("warn");
    let crash = crashes().remove(0);
    let path = dir.join("cut.jsonl");
    std::fs::write(&path, &crash.bytes).unwrap();
    let o = wirecal(&["replay", s(&path), "--out", s(&dir.join("out"))]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    let offset = crash.bytes.len() - crash.cut.len();
    let e = stderr(&o);
    assert!(
        e.contains("warning") && e.contains(s(&path)) && e.contains(&format!("byte {offset}")),
        "{e}"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn journals_started_in_the_same_second_get_names_of_their_own() {
    let dir = scratch("unique");
    let a = Journal::create_unique(&dir, "lab-8x4m-20261214T120000Z").unwrap();
    let b = Journal::create_unique(&dir, "lab-8x4m-20261214T120000Z").unwrap();
    assert_ne!(a.path(), b.path());
    assert_eq!(a.path(), dir.join("lab-8x4m-20261214T120000Z.jsonl"));
    assert_eq!(b.path(), dir.join("lab-8x4m-20261214T120000Z-2.jsonl"));
    // A link planted at the next name is not followed: the name is skipped.
    let victim = dir.join("victim");
    std::fs::write(&victim, b"precious").unwrap();
    #[cfg(unix)]
    std::os::unix::fs::symlink(&victim, dir.join("lab-8x4m-20261214T120000Z-3.jsonl")).unwrap();
    let c = Journal::create_unique(&dir, "lab-8x4m-20261214T120000Z").unwrap();
    assert_eq!(c.path(), dir.join("lab-8x4m-20261214T120000Z-4.jsonl"));
    assert_eq!(std::fs::read(&victim).unwrap(), b"precious");
    // Each holds its own session record only.
    for j in [&a, &b, &c] {
        assert_eq!(read_journal(j.path()).unwrap().records.len(), 1);
    }
    // Creating a journal where one exists is refused.
    let e = Journal::create(a.path()).err().expect("refused");
    assert!(e.to_string().contains("exists"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The fixture with each record `edit` changes (returning true) written anew, to
/// `dir/name`; and the (last) line number edited.
fn edited_fixture(
    dir: &Path,
    name: &str,
    edit: impl Fn(&mut serde_json::Value) -> bool,
) -> (PathBuf, usize) {
    let mut line_no = 0;
    let text: String = fixture_lines()
        .into_iter()
        .enumerate()
        .map(|(k, l)| {
            let mut v: serde_json::Value = serde_json::from_str(&l).unwrap();
            if edit(&mut v) {
                line_no = k + 1;
                format!("{}\n", serde_json::to_string(&v).unwrap())
            } else {
                l
            }
        })
        .collect();
    let path = dir.join(name);
    std::fs::write(&path, text).unwrap();
    (path, line_no)
}

/// Whether a record is an action whose text starts with `prefix`.
fn is_action(v: &serde_json::Value, prefix: &str) -> bool {
    v["kind"] == "action" && v["text"].as_str().is_some_and(|t| t.starts_with(prefix))
}

/// The fixture with sample `p3`'s last reading dropped.
fn short_sample_journal(dir: &Path) -> (PathBuf, usize) {
    edited_fixture(dir, "short.jsonl", |v| {
        let p3 = v["kind"] == "sample" && v["id"] == "p3";
        if p3 {
            v["readings"].as_array_mut().unwrap().pop();
        }
        p3
    })
}

/// `replay` and `calibrate` both refuse the journal as bad input: their messages.
fn refusals_of_replay_and_calibrate(dir: &Path, journal: &Path) -> Vec<String> {
    let out = dir.join("out");
    let profile = dir.join("c.yaml");
    [
        vec!["replay", s(journal), "--out", s(&out)],
        vec!["calibrate", "--samples", s(journal), "--out", s(&profile)],
    ]
    .iter()
    .map(|args| {
        let o = wirecal(args);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stdout(&o));
        stderr(&o)
    })
    .collect()
}

#[test]
fn a_sample_with_the_wrong_number_of_readings_is_refused_by_every_reader() {
    let dir = scratch("count");
    let (path, line) = short_sample_journal(&dir);
    assert!(line > 0);
    let contents = read_journal(&path).unwrap();
    let e = resume::check(&contents, 8).unwrap_err();
    assert!(
        e.contains(&format!("line {line}")) && e.contains("`p3` has 7 readings"),
        "{e}"
    );
    resume::check(&read_journal(Path::new(FIXTURE)).unwrap(), 8).unwrap();
    for e in refusals_of_replay_and_calibrate(&dir, &path) {
        assert!(
            e.contains("`p3` has 7 readings") && e.contains(&format!("line {line}")),
            "{e}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_calibration_record_with_a_malformed_sigma_or_stage_list_is_refused() {
    let dir = scratch("calrec");
    for (bad, why) in [
        ("sigma=nan,-1", "sigma=`nan,-1`"),
        ("stages=bogus", "unknown stage `bogus`"),
    ] {
        let field = format!("{}=", bad.split('=').next().unwrap());
        let (path, line_no) = edited_fixture(&dir, "bad.jsonl", |v| {
            if !is_action(v, "wizard.calibrate ") {
                return false;
            }
            let text: Vec<&str> = v["text"]
                .as_str()
                .unwrap()
                .split(' ')
                .map(|w| if w.starts_with(&field) { bad } else { w })
                .collect();
            v["text"] = serde_json::Value::String(text.join(" "));
            true
        });
        let o = wirecal(&["replay", s(&path), "--out", s(&dir.join("out"))]);
        assert_eq!(o.status.code(), Some(2), "{bad}: {}", stdout(&o));
        let e = stderr(&o);
        assert!(
            e.contains(&format!("line {line_no}")) && e.contains(why),
            "{bad}: {e}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_output_is_a_regular_file_or_nothing_never_an_input_never_replaced_unasked() {
    let dir = scratch("out");
    let samples = dir.join("samples.jsonl");
    std::fs::copy(FIXTURE, &samples).unwrap();
    let profile = dir.join("nominal.yaml");
    std::fs::copy(PROFILE, &profile).unwrap();
    let fifo = dir.join("fifo");
    mkfifo(&fifo);
    let victim = dir.join("victim.yaml");
    std::fs::write(&victim, b"precious").unwrap();
    let link = dir.join("link.yaml");
    std::os::unix::fs::symlink(&victim, &link).unwrap();
    let hard = dir.join("hard.yaml");
    std::fs::hard_link(&samples, &hard).unwrap();
    let calibrate = |out: &Path, extra: &[&str]| {
        let mut args = vec![
            "calibrate",
            "--samples",
            s(&samples),
            "--profile",
            s(&profile),
            "--out",
            s(out),
        ];
        args.extend_from_slice(extra);
        wirecal(&args)
    };
    for (out, what) in [
        (Path::new("/dev/null"), "a character device"),
        (Path::new("/dev/full"), "a character device"),
        (Path::new("/dev/stdout"), "a symbolic link"),
        (fifo.as_path(), "a FIFO"),
        (link.as_path(), "a symbolic link"),
        (dir.as_path(), "a directory"),
        (samples.as_path(), "the same file as --samples"),
        (hard.as_path(), "the same file as --samples"),
        (profile.as_path(), "the same file as --profile"),
    ] {
        let o = calibrate(out, &["--force"]);
        assert_eq!(
            o.status.code(),
            Some(2),
            "{}: {}",
            out.display(),
            stdout(&o)
        );
        assert!(
            stderr(&o).contains(what),
            "{}: {}",
            out.display(),
            stderr(&o)
        );
    }
    // Nothing was replaced or written through.
    assert_eq!(std::fs::read(&victim).unwrap(), b"precious");
    assert!(
        std::fs::symlink_metadata(&link)
            .unwrap()
            .file_type()
            .is_symlink()
    );
    assert_eq!(
        std::fs::read(&samples).unwrap(),
        std::fs::read(FIXTURE).unwrap()
    );
    assert_eq!(
        std::fs::read(&profile).unwrap(),
        std::fs::read(PROFILE).unwrap()
    );
    use std::os::unix::fs::FileTypeExt;
    assert!(std::fs::metadata(&fifo).unwrap().file_type().is_fifo());

    // An existing file only with --force.
    let existing = dir.join("calibrated.yaml");
    std::fs::write(&existing, b"old").unwrap();
    let o = calibrate(&existing, &[]);
    assert_eq!(o.status.code(), Some(2));
    assert!(stderr(&o).contains("--force"), "{}", stderr(&o));
    assert_eq!(std::fs::read(&existing).unwrap(), b"old");
    let o = calibrate(&existing, &["--force"]);
    assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
    assert!(
        std::fs::read_to_string(&existing)
            .unwrap()
            .contains("calibration:")
    );

    // plan --out and replay --journal are checked alike.
    for (args, what) in [
        (
            vec![
                "plan",
                "--profile",
                s(&profile),
                "--poses",
                "8",
                "--out",
                "/dev/null",
            ],
            "a character device",
        ),
        (
            vec![
                "plan",
                "--profile",
                s(&profile),
                "--poses",
                "8",
                "--out",
                s(&profile),
            ],
            "the same file as --profile",
        ),
        (
            vec![
                "replay",
                "--script",
                "fixtures/sessions/lab-moved.script",
                "--sim",
                "fixtures/sim/lab-moved.yaml",
                "--out",
                s(&dir.join("script-out")),
                "--journal",
                s(&fifo),
            ],
            "a FIFO",
        ),
        (
            vec![
                "replay",
                "--script",
                "fixtures/sessions/lab-moved.script",
                "--sim",
                "fixtures/sim/lab-moved.yaml",
                "--out",
                s(&victim),
            ],
            "not a directory",
        ),
    ] {
        let o = wirecal(&args);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stdout(&o));
        assert!(stderr(&o).contains(what), "{args:?}: {}", stderr(&o));
    }
    assert_eq!(
        std::fs::read(&profile).unwrap(),
        std::fs::read(PROFILE).unwrap()
    );
    let _ = std::fs::remove_dir_all(&dir);
}

/// The fixture with `wizard.exported` naming `path`.
fn exported_as(dir: &Path, path: &Path) -> PathBuf {
    edited_fixture(dir, "exported.jsonl", |v| {
        let exported = is_action(v, "wizard.exported ");
        if exported {
            v["text"] = serde_json::Value::String(format!("wizard.exported {}", s(path)));
        }
        exported
    })
    .0
}

#[test]
fn replay_reads_only_a_regular_file_where_the_journal_says_the_profile_went() {
    let dir = scratch("live");
    let fifo = dir.join("fifo");
    mkfifo(&fifo);
    for live in [Path::new("/dev/zero"), fifo.as_path()] {
        let journal = exported_as(&dir, live);
        let out = dir.join("out");
        let o = wirecal(&["replay", s(&journal), "--out", s(&out), "--json"]);
        assert_eq!(o.status.code(), Some(0), "{}", stderr(&o));
        let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
        assert_eq!(v["live_comparison"], "refused", "{}", live.display());
        let e = stderr(&o);
        assert!(
            e.contains(s(live)) && e.contains("not a regular file"),
            "{e}"
        );
        let _ = std::fs::remove_dir_all(&out);
    }
    // A regular file that is not there is still just not compared.
    let journal = exported_as(&dir, &dir.join("gone.yaml"));
    let o = wirecal(&[
        "replay",
        s(&journal),
        "--out",
        s(&dir.join("out")),
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_str(&stdout(&o)).unwrap();
    assert_eq!(v["live_comparison"], "not found");
    let _ = std::fs::remove_dir_all(&dir);
}

fn run_script(dir: &Path, script: &str) -> Output {
    let path = dir.join("test.script");
    std::fs::write(&path, script).unwrap();
    wirecal(&[
        "replay",
        "--script",
        s(&path),
        "--sim",
        "fixtures/sim/lab-moved.yaml",
        "--out",
        s(&dir.join("out")),
    ])
}

#[test]
fn a_script_ends_at_the_wizards_refusal_naming_the_line() {
    let dir = scratch("refusal");
    // `calibrate` before any sample: step 5 is refused (it waited 600 s).
    let o = run_script(&dir, "next\nnext\nattach all\nnext\ncalibrate\n");
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(
        e.contains("script line 5") && e.contains("refused") && e.contains("capture at least"),
        "{e}"
    );
    // Stages that need external poses on samples without any.
    let _ = std::fs::remove_dir_all(dir.join("out"));
    let o = run_script(
        &dir,
        "next\nnext\nattach all\nnext\nexternal none\ngoto next\ncapture\ncalibrate stages=explicit\n",
    );
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(
        e.contains("script line 8") && e.contains("start from external poses"),
        "{e}"
    );
    // `accept` with nothing to accept and `next` refused end at once, too.
    let _ = std::fs::remove_dir_all(dir.join("out"));
    let o = run_script(&dir, "next\nnext\nnext\n");
    assert_eq!(o.status.code(), Some(1));
    let e = stderr(&o);
    assert!(e.contains("script line 3") && e.contains("slack"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn malformed_script_values_are_refused_with_the_line() {
    let dir = scratch("values");
    for (line, why) in [
        (
            "calibrate sigma=nan,-1",
            "expected `calibrate` or `calibrate stages=…`",
        ),
        ("calibrate stages=bogus", "unknown stage `bogus`"),
        ("calibrate sigma=nan,-1 stages=bogus", "unknown action"),
        ("wait nan", "expected a number ≥ 0"),
        ("wait 1e308", "at most 3600 s"),
        ("fault silence 1e9", "at most 3600 s"),
        ("fault dropout 2 1e308", "at most 3600 s"),
        ("fault outlier 1e308", "at most 100 m"),
    ] {
        let o = run_script(&dir, &format!("next\n{line}\n"));
        assert_eq!(o.status.code(), Some(2), "{line}");
        let e = stderr(&o);
        assert!(
            e.contains("script line 2") && e.contains(why),
            "{line}: {e}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A journal whose nominal profile is broken: the message names it once.
#[test]
fn a_broken_journal_nominal_is_named_once() {
    let dir = scratch("nominal");
    let (path, _) = edited_fixture(&dir, "nominal.jsonl", |v| {
        let nominal = is_action(v, "wizard.nominal-profile ");
        if nominal {
            let text = v["text"]
                .as_str()
                .unwrap()
                .replacen("radius: ", "radius: -", 1);
            v["text"] = serde_json::Value::String(text);
        }
        nominal
    });
    for e in refusals_of_replay_and_calibrate(&dir, &path) {
        assert_eq!(e.matches("the journal's nominal profile").count(), 1, "{e}");
        assert!(e.contains("the journal's nominal profile:"), "{e}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// A profile is read only from a regular file: a FIFO or a device named as `--profile`
/// (or to `check`) is refused at once instead of blocking or reading without end.
#[test]
fn a_profile_is_read_only_from_a_regular_file() {
    let dir = scratch("profile-fifo");
    let fifo = dir.join("profile.yaml");
    mkfifo(&fifo);
    for args in [
        vec!["check", s(&fifo)],
        vec!["check", "/dev/zero"],
        vec!["ik", "--profile", s(&fifo), "--pose", "0 0 1.3 0 0 0"],
    ] {
        // A reader that opened the FIFO would block here for ever (nobody writes to it).
        let o = wirecal(&args);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {}", stderr(&o));
        assert!(
            stderr(&o).contains("not a regular file"),
            "{args:?}: {}",
            stderr(&o)
        );
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// A sample id with an escape sequence (an edited journal) never reaches the wizard's
/// screen or a profile: every reader refuses it, naming the line, with the id made visible.
#[test]
fn a_sample_id_with_control_characters_is_refused_by_every_reader() {
    let dir = scratch("escape-id");
    let (path, line) = edited_fixture(&dir, "escape.jsonl", |v| {
        let p3 = v["kind"] == "sample" && v["id"] == "p3";
        if p3 {
            v["id"] = "p3\u{1b}]0;owned\u{7}".into();
        }
        p3
    });
    let e = resume::check(&read_journal(&path).unwrap(), 8).unwrap_err();
    assert!(
        e.contains(&format!("line {line}")) && !e.contains('\u{1b}'),
        "{e}"
    );
    for e in refusals_of_replay_and_calibrate(&dir, &path) {
        assert!(
            e.contains("control characters") && !e.contains('\u{1b}'),
            "{e}"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}
