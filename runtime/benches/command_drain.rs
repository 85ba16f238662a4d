//! What it costs the world to drain one step's N commands from iceoryx2, as the transport
//! does today (one `cmd` service with N publishers and one subscriber: every `receive()` scans
//! the publishers' connections from the first) against one service per robot (N subscribers,
//! each `receive()` looks at one connection) and against the command table the transport
//! uses now (`murmur_runtime::transport::cmd_table`: one slot per robot, one pass of loads).
//! Same process, same payload, only the drain timed; the ratios are the point.
//!
//!     cargo bench -p murmur-runtime --bench command_drain

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use murmur_runtime::msg::Command;
use murmur_runtime::runs;
use murmur_runtime::transport::cmd_table::CommandTable;
use std::time::{Duration, Instant};

type Svc = ipc::Service;

struct Ports {
    _node: Node<Svc>,
    publishers: Vec<Publisher<Svc, Command, ()>>,
    subscribers: Vec<Subscriber<Svc, Command, ()>>,
}

fn ports(run: &str, n: usize, per_robot: bool) -> Ports {
    let cfg = runs::iceoryx2_config(run).expect("config");
    let node = NodeBuilder::new()
        .config(&cfg)
        .create::<Svc>()
        .expect("node");
    let service = |name: &str, publishers: usize| {
        node.service_builder(&ServiceName::new(name).unwrap())
            .publish_subscribe::<Command>()
            .max_publishers(publishers)
            .max_subscribers(2)
            .history_size(0)
            .subscriber_max_buffer_size(4)
            .enable_safe_overflow(true)
            .open_or_create()
            .expect("service")
    };
    let mut publishers = Vec::new();
    let mut subscribers = Vec::new();
    if per_robot {
        for i in 0..n {
            let s = service(&format!("cmd/{i}"), 2);
            subscribers.push(s.subscriber_builder().create().unwrap());
            publishers.push(s.publisher_builder().create().unwrap());
        }
    } else {
        let s = service("cmd", n + 4);
        subscribers.push(s.subscriber_builder().create().unwrap());
        for _ in 0..n {
            publishers.push(s.publisher_builder().create().unwrap());
        }
    }
    Ports {
        _node: node,
        publishers,
        subscribers,
    }
}

fn drain(c: &mut Criterion) {
    let mut g = c.benchmark_group("command_drain");
    g.measurement_time(Duration::from_secs(3));
    for n in [32usize, 128, 256] {
        for (label, per_robot) in [("one service", false), ("per robot", true)] {
            let run = format!("bench-drain-{}-{n}-{per_robot}", std::process::id());
            let p = ports(&run, n, per_robot);
            g.bench_with_input(BenchmarkId::new(label, n), &n, |b, &n| {
                b.iter_custom(|iters| {
                    let mut total = Duration::ZERO;
                    for _ in 0..iters {
                        for (i, publisher) in p.publishers.iter().enumerate() {
                            let cmd = Command {
                                robot: i as u32,
                                ..Command::default()
                            };
                            publisher.send_copy(cmd).unwrap();
                        }
                        let t = Instant::now();
                        let mut got = 0;
                        for s in &p.subscribers {
                            while let Some(c) = s.receive().unwrap() {
                                std::hint::black_box(c);
                                got += 1;
                            }
                        }
                        total += t.elapsed();
                        assert_eq!(got, n);
                    }
                    total
                })
            });
            drop(p);
            runs::cleanup(&run);
        }
        let run = format!("bench-drain-{}-{n}-table", std::process::id());
        let table = CommandTable::create(&run, n).expect("command table");
        let mut taken = vec![0u64; n];
        g.bench_with_input(BenchmarkId::new("command table", n), &n, |b, &n| {
            b.iter_custom(|iters| {
                let mut total = Duration::ZERO;
                for _ in 0..iters {
                    for i in 0..n {
                        table.write(&Command {
                            robot: i as u32,
                            ..Command::default()
                        });
                    }
                    let t = Instant::now();
                    let mut got = 0;
                    for (i, seen) in taken.iter_mut().enumerate() {
                        if let Some(c) = table.take(i, seen) {
                            std::hint::black_box(c);
                            got += 1;
                        }
                    }
                    total += t.elapsed();
                    assert_eq!(got, n);
                }
                total
            })
        });
        drop(table);
        runs::cleanup(&run);
    }
    g.finish();
}

criterion_group!(benches, drain);
criterion_main!(benches);
