//! Nothing to link: this crate only holds the criterion benches of `rsdfm-codec` (`cargo bench -p
//! rsdfm-codec-bench`), so that the codec's own test build never compiles criterion and its dependencies.
