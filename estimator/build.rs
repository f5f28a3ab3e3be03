fn main() {
    // Clarabel's SDP support calls BLAS/LAPACK through the `blas-src`/`lapack-src` features;
    // we link the system OpenBLAS (Debian: libopenblas-dev). See docs/dependencies in README.
    println!("cargo:rustc-link-lib=dylib=openblas");
}
