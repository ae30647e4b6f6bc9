//! Tests that cannot run everywhere: one place that decides whether a missing prerequisite
//! skips a test or fails it.
//!
//! A user's clone may lack what some tests need (the CARLA towns in `../shared/maps/carla`, for
//! example), and those tests skip with one line saying what and why. CI must never pass by
//! skipping: `.ci/run` sets [`REQUIRE_ALL_TESTS`], under which every such skip is a failure.

/// The environment variable under which a test that would skip fails instead (any value but
/// empty or `0`).
pub const REQUIRE_ALL_TESTS: &str = "REQUIRE_ALL_TESTS";

/// Whether [`REQUIRE_ALL_TESTS`] is set.
pub fn skips_forbidden() -> bool {
    std::env::var(REQUIRE_ALL_TESTS).is_ok_and(|v| !v.is_empty() && v != "0")
}

/// Skips `what` because of `why`: prints one line, or panics under [`REQUIRE_ALL_TESTS`].
pub fn skip(what: &str, why: &str) {
    if skips_forbidden() {
        panic!("{what} cannot run: {why} ({REQUIRE_ALL_TESTS} forbids skipping it)");
    }
    // Written to the stderr handle, not through `eprintln!`, which the test harness captures
    // and hides for a passing test: the skip must be seen.
    use std::io::Write;
    let _ = writeln!(
        std::io::stderr(),
        "SKIPPED: {what}: {why} (set {REQUIRE_ALL_TESTS}=1 to make this a failure)"
    );
}
