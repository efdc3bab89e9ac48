//! Test-only support for every crate's tests. A check that cannot run here says so through
//! [`skip`]: it prints a notice and appends a line to the file named by [`LOG_ENV`], which the
//! test entry point (`scripts/test`) reads to list every skip with its reason. `cargo test`
//! counts such a test as passed, so without this record a skip would look like a pass.

use std::io::Write;
use std::process::{Command, Stdio};

/// The file `scripts/test` collects skips in: one `check<TAB>reason<TAB>covered_by` per line.
pub const LOG_ENV: &str = "VLA_TEST_SKIP_LOG";

/// Why a check cannot run, which decides whether CI may accept the skip.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Missing {
    /// A package `scripts/test` installs (pip, apt): with `CI=true` the skip is a failure.
    Installable,
    /// Something no script can supply (a CPU feature, a taken port, a Docker engine).
    Environment,
    /// Deliberately left to a later pass of `scripts/test` (e.g. `"mkl"`), which runs it; the
    /// summary drops the skip when that pass ran.
    LaterPass(&'static str),
}

/// Records that `check` did not run because of `reason`; the caller returns right after.
///
/// # Panics
/// With `CI=true`, when the missing dependency is [`Missing::Installable`]: CI installs it, so
/// a skip there hides a broken install.
pub fn skip(check: &str, reason: &str, missing: Missing) {
    if missing == Missing::Installable && std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("{check}: {reason}; with CI=true this check may not skip (scripts/test installs what it needs)");
    }
    eprintln!("notice: skipped {check}: {reason}");
    let Some(path) = std::env::var_os(LOG_ENV) else { return };
    let clean = |s: &str| s.replace(['\t', '\n'], " ");
    let covered = match missing {
        Missing::LaterPass(pass) => pass,
        _ => "",
    };
    // One write per line, in append mode: lines from parallel tests do not interleave.
    let line = format!("{}\t{}\t{covered}\n", clean(check), clean(reason));
    if let Ok(mut f) = std::fs::OpenOptions::new().create(true).append(true).open(path) {
        let _ = f.write_all(line.as_bytes());
    }
}

/// Whether `program args…` starts and exits 0: the probe for an optional dependency.
pub fn runs(program: &str, args: &[&str]) -> bool {
    Command::new(program).args(args).stdout(Stdio::null()).stderr(Stdio::null()).status().is_ok_and(|s| s.success())
}

/// CRC-32 (IEEE, as PNG chunks carry it): tests that build or corrupt PNGs recompute it.
pub fn crc32(bytes: &[u8]) -> u32 {
    let mut c = 0xFFFF_FFFFu32;
    for &b in bytes {
        c ^= b as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
        }
    }
    !c
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn runs_tells_a_working_command_from_a_missing_one() {
        assert!(runs("true", &[]));
        assert!(!runs("false", &[]));
        assert!(!runs("/nonexistent/vla-testkit-probe", &[]));
    }

    #[test]
    fn crc32_matches_the_standard_check_value() {
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
        assert_eq!(crc32(b"IEND"), 0xAE42_6082);
    }

    /// The only test here that touches the environment, so setting the variable races nothing.
    #[test]
    fn a_skip_appends_one_clean_line_naming_its_later_pass() {
        let log = std::env::temp_dir().join(format!("vla-testkit-{}.log", std::process::id()));
        let _ = std::fs::remove_file(&log);
        std::env::set_var(LOG_ENV, &log);
        skip("cpu tier", "no avx512f\tfound", Missing::Environment);
        skip("blas parity", "VLA_SERVE_BLAS unset", Missing::LaterPass("mkl"));
        let text = std::fs::read_to_string(&log).unwrap_or_default();
        let _ = std::fs::remove_file(&log);
        assert_eq!(text, "cpu tier\tno avx512f found\t\nblas parity\tVLA_SERVE_BLAS unset\tmkl\n");
    }
}
