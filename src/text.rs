//! Text that reaches a terminal or an error message: control characters made visible, long
//! tokens shortened.

use std::borrow::Cow;

/// Whether `c` must not reach a terminal raw: control characters (escape sequences start
/// with ESC or the C1 CSI) other than newline and tab, and the bidirectional overrides that
/// make text display in another order than it reads.
fn is_unsafe(c: char) -> bool {
    (c.is_control() && c != '\n' && c != '\t')
        || matches!(c, '\u{202a}'..='\u{202e}' | '\u{2066}'..='\u{2069}')
}

/// `text` with every character that could drive a terminal written as a visible escape,
/// `\u{1b}`; text without any is returned as it is.
pub fn sanitize_for_terminal(text: &str) -> Cow<'_, str> {
    if !text.chars().any(is_unsafe) {
        return Cow::Borrowed(text);
    }
    let mut out = String::with_capacity(text.len() + 8);
    for c in text.chars() {
        if is_unsafe(c) {
            out.push_str(&format!("\\u{{{:x}}}", c as u32));
        } else {
            out.push(c);
        }
    }
    Cow::Owned(out)
}

/// Width of a table column holding `texts`: the longest, within `min..=max`, so that a
/// format width never overflows (`{:<width$}` panics beyond 65535); longer text only shifts
/// its row.
pub fn column_width<'a>(texts: impl Iterator<Item = &'a str>, min: usize, max: usize) -> usize {
    texts
        .map(|t| t.chars().count())
        .max()
        .unwrap_or(min)
        .clamp(min, max)
}

/// The longest token an error message quotes whole, in characters.
pub const MAX_QUOTED_CHARS: usize = 40;

/// `token` as an error message quotes it: cut to [`MAX_QUOTED_CHARS`] with the full length
/// said, so that a 309-digit number or a 65536-character name is not echoed back.
pub fn truncate(token: &str) -> Cow<'_, str> {
    let count = token.chars().count();
    if count <= MAX_QUOTED_CHARS {
        return Cow::Borrowed(token);
    }
    let head: String = token.chars().take(MAX_QUOTED_CHARS - 8).collect();
    Cow::Owned(format!("{head}… ({count} characters)"))
}

/// `message` with every token between backticks or double quotes longer than
/// [`MAX_QUOTED_CHARS`] cut (see [`truncate`]).
pub fn truncate_quoted(message: &str) -> Cow<'_, str> {
    match truncate_between(message, '`') {
        Cow::Borrowed(m) => truncate_between(m, '"'),
        Cow::Owned(m) => Cow::Owned(truncate_between(&m, '"').into_owned()),
    }
}

fn truncate_between(message: &str, quote: char) -> Cow<'_, str> {
    let parts: Vec<&str> = message.split(quote).collect();
    // Odd-indexed parts are quoted, provided the backticks pair up.
    if parts.len() < 3
        || !parts
            .iter()
            .skip(1)
            .step_by(2)
            .any(|p| p.chars().count() > MAX_QUOTED_CHARS)
    {
        return Cow::Borrowed(message);
    }
    let mut out = String::new();
    for (i, p) in parts.iter().enumerate() {
        if i > 0 {
            out.push(quote);
        }
        if i % 2 == 1 && i + 1 < parts.len() {
            out.push_str(&truncate(p));
        } else {
            out.push_str(p);
        }
    }
    Cow::Owned(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn escapes_are_made_visible_and_plain_text_kept() {
        assert_eq!(sanitize_for_terminal("w1\tok\n"), "w1\tok\n");
        assert_eq!(
            sanitize_for_terminal("a\u{1b}[2Jb\u{9b}c\rd\u{202e}"),
            "a\\u{1b}[2Jb\\u{9b}c\\u{d}d\\u{202e}"
        );
    }

    #[test]
    fn long_quoted_tokens_are_cut() {
        let digits = "1".repeat(309);
        let m = format!("invalid type: floating point `{digits}`, expected a number");
        let cut = truncate_quoted(&m);
        assert!(cut.len() < 120, "{cut}");
        assert!(cut.contains("(309 characters)"), "{cut}");
        assert_eq!(truncate_quoted("`short` and `x`"), "`short` and `x`");
        let m = format!("invalid type: string \"{digits}\", expected");
        assert!(truncate_quoted(&m).contains("(309 characters)\""));
    }
}
