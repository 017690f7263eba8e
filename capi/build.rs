//! Tells the tests where the server binary is: they reuse the Rust suite's
//! `tests/util.rs`, which launches `serve` through
//! `env!("CARGO_BIN_EXE_encoder-estimator")` — a variable cargo sets only for
//! the tests of the package that owns the binary. Here it is the same
//! workspace target directory's `encoder-estimator` (`cargo build --release`
//! or the Rust suite builds it; the tests say so when it is missing).
fn main() {
    let out = std::env::var_os("OUT_DIR").expect("cargo sets OUT_DIR");
    // OUT_DIR is <target>/<profile>/build/<package>-<hash>/out.
    let profile_dir = std::path::Path::new(&out)
        .ancestors()
        .nth(3)
        .expect("OUT_DIR lies in <target>/<profile>/build/<pkg>/out");
    println!(
        "cargo:rustc-env=CARGO_BIN_EXE_encoder-estimator={}",
        profile_dir.join("encoder-estimator").display()
    );
    println!("cargo:rustc-env=EE_PROFILE_DIR={}", profile_dir.display());
    println!("cargo:rerun-if-changed=build.rs");
}
