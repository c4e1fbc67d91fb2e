//! How every fieldctl binary ends: an error is one line on stderr, never a backtrace.
//!
//! `main` returning `Err` lets the standard library print the error's `Debug` form, which
//! for `anyhow` is several lines and, with `RUST_BACKTRACE=1`, a stack backtrace. A
//! refused configuration or a run that did not complete is an expected outcome, so the
//! binaries end through [`exit_code`] instead:
//!
//! ```no_run
//! use std::process::ExitCode;
//! fn main() -> ExitCode {
//!     fieldctl_ipc::exit::exit_code(try_main())
//! }
//! fn try_main() -> Result<(), std::io::Error> {
//!     Ok(())
//! }
//! ```

use std::fmt::Display;
use std::process::{ExitCode, Termination};

/// The one stderr line for an error: `error: <message>: <cause>: ...` (the alternate
/// `Display`, which for `anyhow::Error` joins the cause chain with `": "`). Line breaks
/// inside a message (e.g. a TOML parser's source excerpt) and runs of blanks are folded
/// into single spaces, so the result is always exactly one line.
pub fn error_line(e: &impl Display) -> String {
    let text = format!("{e:#}");
    let words: Vec<&str> = text.split_whitespace().collect();
    if words.is_empty() {
        "error: (no message)".to_string()
    } else {
        format!("error: {}", words.join(" "))
    }
}

/// End `main`: `Ok(t)` exits as `t` does (`()` is success, an `ExitCode` is itself);
/// `Err(e)` prints [`error_line`] to stderr and exits with status 1.
pub fn exit_code<T: Termination, E: Display>(result: Result<T, E>) -> ExitCode {
    match result {
        Ok(t) => t.report(),
        Err(e) => {
            eprintln!("{}", error_line(&e));
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Chain;
    impl Display for Chain {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            if f.alternate() {
                f.write_str("stack file x.toml: TOML parse error at line 1\n  |\n1 | a =\n  |    ^\nexpected a value\n")
            } else {
                f.write_str("stack file x.toml")
            }
        }
    }

    #[test]
    fn error_line_is_one_line_with_the_alternate_form() {
        let l = error_line(&Chain);
        assert_eq!(
            l,
            "error: stack file x.toml: TOML parse error at line 1 | 1 | a = | ^ expected a value"
        );
        assert!(!l.contains('\n'));
        assert_eq!(error_line(&""), "error: (no message)");
        assert_eq!(error_line(&"refused"), "error: refused");
    }
}
