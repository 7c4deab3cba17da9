//! The profile store: one file per reconfiguration, `<root>/<robot>/<UTC time>-<label>.yaml`,
//! written atomically and never overwritten, each recording where it came from. The history
//! of a robot is the store's directory in time order.

use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use super::{Profile, ProfileError, Provenance};

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("{0}")]
    Profile(#[from] ProfileError),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{0} already exists: stored profiles are never overwritten")]
    Exists(PathBuf),
    #[error("no stored profiles for robot `{robot}` under {root}")]
    Empty { robot: String, root: PathBuf },
}

/// `(20261213T234500Z, 2026-12-13T23:45:00Z)` for a time: the file-name stamp and RFC 3339.
pub fn utc_stamp(t: SystemTime) -> (String, String) {
    let secs = t
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0) as i64;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    let (h, m, s) = (rem / 3600, rem % 3600 / 60, rem % 60);
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    (
        format!("{year:04}{month:02}{day:02}T{h:02}{m:02}{s:02}Z"),
        format!("{year:04}-{month:02}-{day:02}T{h:02}:{m:02}:{s:02}Z"),
    )
}

/// A name made safe for a file name: letters, digits, `.`, `_`, `-`; anything else `-`.
fn file_safe(name: &str) -> String {
    let s: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-') {
                c
            } else {
                '-'
            }
        })
        .collect();
    if s.is_empty() || s.starts_with('.') {
        format!("_{s}")
    } else {
        s
    }
}

/// The directory that holds a robot's profiles.
pub fn robot_dir(root: &Path, robot: &str) -> PathBuf {
    root.join(file_safe(robot))
}

/// Store a profile as `<root>/<robot>/<UTC time>-<label>.yaml`, with its provenance: the
/// time, the robot's latest stored profile before it, the session journal's SHA-256 (if it
/// came from a session) and this wirecal's version. Returns the path written.
pub fn store(
    profile: &Profile,
    root: &Path,
    now: SystemTime,
    session_sha256: Option<String>,
) -> Result<PathBuf, StoreError> {
    let dir = robot_dir(root, &profile.robot_name);
    std::fs::create_dir_all(&dir).map_err(|source| StoreError::Io {
        path: dir.clone(),
        source,
    })?;
    let previous = stored_files(&dir)?.last().map(|p| p.display().to_string());
    let (stamp, created) = utc_stamp(now);
    // Two stores within one second (a replay run twice) get `-2`, `-3`, …: never over an
    // earlier one, never an error for it.
    let label = file_safe(&profile.label);
    let path = (1..1000)
        .map(|k| match k {
            1 => dir.join(format!("{stamp}-{label}.yaml")),
            _ => dir.join(format!("{stamp}-{label}-{k}.yaml")),
        })
        .find(|p| !p.exists())
        .unwrap_or_else(|| dir.join(format!("{stamp}-{label}.yaml")));
    if path.exists() {
        return Err(StoreError::Exists(path));
    }
    let mut stored = profile.clone();
    stored.provenance = Some(Provenance {
        created,
        previous,
        session_sha256,
        wirecal_version: env!("CARGO_PKG_VERSION").to_owned(),
    });
    let text = stored.to_checked_yaml(&path)?;
    crate::fsutil::write_new(&path, text.as_bytes()).map_err(|source| {
        if source.kind() == std::io::ErrorKind::AlreadyExists {
            StoreError::Exists(path.clone())
        } else {
            StoreError::Io {
                path: path.clone(),
                source,
            }
        }
    })?;
    Ok(path)
}

/// The `.yaml` files of a robot's directory in time order (their names start with the stamp).
fn stored_files(dir: &Path) -> Result<Vec<PathBuf>, StoreError> {
    yaml_files(dir, |n| n.len() > 17 && n.as_bytes()[8] == b'T')
}

/// The `.yaml` files of `dir` whose names pass `keep` (hidden files never do), sorted by
/// name; none when the directory does not exist.
pub fn yaml_files(dir: &Path, keep: impl Fn(&str) -> bool) -> Result<Vec<PathBuf>, StoreError> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(source) => {
            return Err(StoreError::Io {
                path: dir.to_owned(),
                source,
            });
        }
    };
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension().is_some_and(|x| x == "yaml")
                && p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| !n.starts_with('.') && keep(n))
        })
        .collect();
    // By name without `.yaml`: `…Z-label.yaml` comes before `…Z-label-2.yaml`.
    files.sort_by_key(|p| p.with_extension(""));
    Ok(files)
}

/// One reconfiguration in a robot's history.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct HistoryEntry {
    pub path: String,
    pub created: Option<String>,
    pub label: String,
    /// Calibration stages run, if it was calibrated.
    pub stages: Vec<String>,
    /// RMS reading residual over all wires at the end of its last stage, m.
    pub residual_rms: Option<f64>,
    pub samples_used: Option<usize>,
    pub previous: Option<String>,
}

/// The reconfigurations of a robot, oldest first. Files that do not load are an error that
/// names them (a store is not edited by hand).
pub fn history(root: &Path, robot: &str) -> Result<Vec<HistoryEntry>, StoreError> {
    let dir = robot_dir(root, robot);
    let files = stored_files(&dir)?;
    if files.is_empty() {
        return Err(StoreError::Empty {
            robot: robot.to_owned(),
            root: root.to_owned(),
        });
    }
    files
        .iter()
        .map(|path| {
            let p = Profile::load(path)?;
            let last = p.calibration.as_ref().and_then(|c| c.residuals.last());
            Ok(HistoryEntry {
                path: path.display().to_string(),
                created: p.provenance.as_ref().map(|v| v.created.clone()),
                label: p.label.clone(),
                stages: p
                    .calibration
                    .as_ref()
                    .map(|c| c.stages.clone())
                    .unwrap_or_default(),
                residual_rms: last.map(|r| {
                    (r.rms.iter().map(|x| x * x).sum::<f64>() / r.rms.len().max(1) as f64).sqrt()
                }),
                samples_used: p.calibration.as_ref().map(|c| c.samples_used),
                previous: p.provenance.as_ref().and_then(|v| v.previous.clone()),
            })
        })
        .collect()
}
