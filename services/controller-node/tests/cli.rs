//! `wmr-controller` refuses bad arguments with a clear error (and, as a side effect of having an
//! integration test, cargo builds the binary for the stack tests).

#[test]
fn bad_arguments_are_refused_naming_them() {
    wmr_test_support::bad_process_arguments_are_refused(env!("CARGO_BIN_EXE_wmr-controller"));
}
