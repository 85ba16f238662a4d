//! `include/murmur_msgs.h` describes the Rust messages exactly: compile it with the system C
//! compiler and compare every size, offset and frame-layout formula.

use murmur_runtime::msg::{Command, DistMsg, FrameHeader, FrameLayout};
use std::mem::{offset_of, size_of};
use std::process::Command as Process;

#[test]
fn c_header_matches_the_rust_layouts() {
    let dir = std::env::temp_dir().join(format!("murmur-c-header-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let src = dir.join("probe.c");
    let exe = dir.join("probe");
    std::fs::write(
        &src,
        r#"
#include <stdio.h>
#include <stddef.h>
#include "murmur_msgs.h"
#define P(t, f) printf(#t "." #f " %zu\n", offsetof(t, f))
int main(void) {
    printf("frame_header %zu\n", sizeof(murmur_frame_header));
    P(murmur_frame_header, version); P(murmur_frame_header, n_robots); P(murmur_frame_header, n_flocks);
    P(murmur_frame_header, config_hash); P(murmur_frame_header, step); P(murmur_frame_header, sim_time);
    P(murmur_frame_header, stamp_ns); P(murmur_frame_header, shutdown);
    printf("dist_msg %zu\n", sizeof(murmur_dist_msg));
    P(murmur_dist_msg, version); P(murmur_dist_msg, robot); P(murmur_dist_msg, step);
    P(murmur_dist_msg, stamp_ns); P(murmur_dist_msg, probs);
    printf("command %zu\n", sizeof(murmur_command));
    P(murmur_command, version); P(murmur_command, robot); P(murmur_command, step); P(murmur_command, accel);
    P(murmur_command, frame_stamp_ns); P(murmur_command, recv_ns); P(murmur_command, decided_ns);
    P(murmur_command, sent_ns);
    unsigned ns[] = {1, 7, 8, 128, 1001};
    for (int k = 0; k < 5; k++) for (unsigned f = 1; f <= 3; f++)
        printf("words %u %u %u\n", ns[k], f, murmur_frame_words(ns[k], f));
    return 0;
}
"#,
    )
    .unwrap();
    let include = concat!(env!("CARGO_MANIFEST_DIR"), "/include");
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let status = Process::new(&cc)
        .args(["-std=c99", "-Wall", "-Werror", "-I", include, "-o"])
        .arg(&exe)
        .arg(&src)
        .status()
        .unwrap_or_else(|e| {
            panic!("the C compiler `{cc}` must be installed to check the header: {e}")
        });
    assert!(status.success(), "the header does not compile");
    let out = Process::new(&exe).output().unwrap();
    let text = String::from_utf8(out.stdout).unwrap();
    let mut want = vec![format!("frame_header {}", size_of::<FrameHeader>())];
    macro_rules! off {
        ($c:literal, $t:ty, $($f:ident),*) => {
            $(want.push(format!(concat!($c, ".", stringify!($f), " {}"), offset_of!($t, $f)));)*
        };
    }
    off!(
        "murmur_frame_header",
        FrameHeader,
        version,
        n_robots,
        n_flocks,
        config_hash,
        step,
        sim_time,
        stamp_ns,
        shutdown
    );
    want.push(format!("dist_msg {}", size_of::<DistMsg>()));
    off!(
        "murmur_dist_msg",
        DistMsg,
        version,
        robot,
        step,
        stamp_ns,
        probs
    );
    want.push(format!("command {}", size_of::<Command>()));
    off!(
        "murmur_command",
        Command,
        version,
        robot,
        step,
        accel,
        frame_stamp_ns,
        recv_ns,
        decided_ns,
        sent_ns
    );
    for n in [1usize, 7, 8, 128, 1001] {
        for f in 1..=3usize {
            want.push(format!("words {n} {f} {}", FrameLayout::new(n, f).words()));
        }
    }
    let got: Vec<&str> = text.lines().collect();
    assert_eq!(got, want.iter().map(|s| s.as_str()).collect::<Vec<_>>());
    std::fs::remove_dir_all(&dir).ok();
}
