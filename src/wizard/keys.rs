//! Every key the wizard knows, for the key bar and the help overlay (and nothing else: the
//! behaviour is in `update`).

use super::app::Step;

/// Keys that work in every step.
pub const GLOBAL: [(&str, &str); 6] = [
    ("Space", "EMERGENCY STOP"),
    ("R y", "clear E-stop"),
    ("Tab", "next step"),
    ("S-Tab", "back"),
    ("?", "help"),
    ("q", "quit"),
];

/// The keys of one step.
pub fn step_keys(step: Step, simulated: bool) -> Vec<(&'static str, &'static str)> {
    match step {
        Step::Reconfiguration => vec![
            ("↑↓", "choose"),
            ("Enter/x", "tick what changed"),
            ("l", "label"),
            ("p", "starting profile"),
        ],
        Step::Placement => vec![("↑↓←→", "cell"), ("Enter", "edit"), ("Esc", "cancel edit")],
        Step::Attachment => {
            let mut k = vec![
                ("i", "impedance"),
                ("Enter", "confirm"),
                ("t", "pretension"),
                ("↑↓", "wire"),
            ];
            if simulated {
                k.insert(1, ("p", "pull(sim)"));
                k.insert(2, ("a", "hook(sim)"));
            }
            k
        }
        Step::Poses => vec![
            ("g", "next pose"),
            ("Enter", "hold + capture"),
            ("←→↑↓", "jog x y"),
            ("PgUp/Dn", "jog z"),
            ("r", "rotate mode"),
            ("+/-", "step size"),
            ("e", "external source"),
            ("d", "redo last"),
            ("s", "skip pose"),
        ],
        Step::Calibration => vec![
            ("a", "accept"),
            ("r", "run again"),
            ("1-4", "stages"),
            ("↑↓", "scroll"),
        ],
        Step::Export => vec![("w", "write profile"), ("p", "push to controllers")],
    }
}
