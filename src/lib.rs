//! murmur as a library: everything of [`murmur_lab`] under the name `murmur`, so an embedder
//! writes `murmur::RunSpec` and `murmur::Launcher`. This package also holds the `murmur`
//! command line (clap, printing, progress bars); a program that wants the library without the
//! command line's dependencies depends on `murmur-lab` itself.

pub use murmur_lab::*;
