//! Where the official 3DFA reference cases are: cases computed by the official PyTorch code
//! (`shared/fixtures/3dfa-reference`, one folder per case), the oracle the parity tests and
//! `flowactor demo` compare against.
//!
//! The cases live outside the repository (109 MB of checkpoints). A test that needs them asks
//! [`for_test`]: under CI (`CI=true`) a missing folder fails the test with the fix, so nothing is
//! skipped where it matters; elsewhere the test reports itself as not run on the terminal and
//! returns. This module is for tests and diagnostics only; nothing on the control path reads it.

use std::io::Write;
use std::path::{Path, PathBuf};

/// The environment variable naming the `shared/` folder that holds `fixtures/3dfa-reference`.
pub const SHARED_ENV: &str = "FLOWACTOR_SHARED";

/// The reference cases' folder: `$FLOWACTOR_SHARED/fixtures/3dfa-reference`, else
/// `../shared/fixtures/3dfa-reference` beside the workspace root `workspace`. It may not exist.
pub fn dir(workspace: &Path) -> PathBuf {
    let shared = std::env::var_os(SHARED_ENV).map(PathBuf::from).unwrap_or_else(|| workspace.join("../shared"));
    shared.join("fixtures/3dfa-reference")
}

/// [`dir`] for the workspace that holds the crate at `manifest_dir` (its `CARGO_MANIFEST_DIR`).
pub fn dir_of_crate(manifest_dir: &str) -> PathBuf {
    dir(&workspace_of(Path::new(manifest_dir)))
}

/// The folder of case `name` (for example `cam1-keypose`) when its `case.safetensors` is there.
pub fn case(workspace: &Path, name: &str) -> Option<PathBuf> {
    let d = dir(workspace).join(name);
    d.join("case.safetensors").exists().then_some(d)
}

/// The workspace root above `manifest_dir` (a crate's `CARGO_MANIFEST_DIR`): the nearest
/// ancestor holding `Cargo.lock`, else `manifest_dir` itself.
pub fn workspace_of(manifest_dir: &Path) -> PathBuf {
    manifest_dir.ancestors().find(|d| d.join("Cargo.lock").exists()).unwrap_or(manifest_dir).to_path_buf()
}

/// Returns from the calling test, reported as not run, when the official reference cases are
/// absent outside CI (see [`for_test`]); evaluates to their folder otherwise.
#[macro_export]
macro_rules! needs_reference_cases {
    () => {
        match $crate::reference_cases::for_test(
            &$crate::reference_cases::workspace_of(::std::path::Path::new(env!("CARGO_MANIFEST_DIR"))),
            concat!(file!(), ":", line!()),
        ) {
            Some(dir) => dir,
            None => return,
        }
    };
}

/// For a test named `test` that needs the reference cases: their folder when present.
///
/// When absent: under CI (`CI` set to `true` or `1`) this panics, naming the folder and the fix;
/// elsewhere it writes one `not run` line to the terminal (directly, so the test harness's output
/// capture does not hide it) and returns `None`, and the test returns without asserting.
pub fn for_test(workspace: &Path, test: &str) -> Option<PathBuf> {
    let d = dir(workspace);
    if d.join("cam1-keypose/case.safetensors").exists() {
        return Some(d);
    }
    let fix = format!(
        "{} is missing: put the official reference cases there (shared/fixtures/3dfa-reference, \
         laid beside the checkout by CI) or set {SHARED_ENV} to the shared/ folder that holds them",
        d.display()
    );
    let ci = std::env::var("CI").is_ok_and(|v| v == "true" || v == "1");
    assert!(!ci, "{test}: {fix}");
    // The harness captures print!/eprint! of passing tests; a direct write reaches the terminal.
    let _ = writeln!(std::io::stderr(), "flowactor: NOT RUN {test}: {fix}");
    None
}
