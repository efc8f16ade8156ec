use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, Instant};

use super::*;

fn turns(mapping_slices: usize, max_yield_ms: f64) -> Arc<Turns> {
    Arc::new(Turns::new(TurnsConfig {
        mapping_slices,
        max_yield_ms,
    }))
}

/// Blocks until `n` mapping slices wait on `t`.
fn until_waiting(t: &Turns, n: usize) {
    let t0 = Instant::now();
    while t.lock().waiting.len() < n {
        assert!(t0.elapsed() < Duration::from_secs(10), "no slice asked");
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// A mapping slice does not start while a frame is being tracked; it starts when tracking
/// ends.
#[test]
fn mapping_gives_way_to_tracking() {
    let t = turns(1, 60_000.0);
    let tracking = t.tracking();
    let (tx, rx) = mpsc::channel();
    let t2 = t.clone();
    let mapper = std::thread::spawn(move || {
        let turn = t2.mapping();
        tx.send(Instant::now()).unwrap();
        drop(turn);
    });
    until_waiting(&t, 1);
    std::thread::sleep(Duration::from_millis(100));
    assert!(rx.try_recv().is_err(), "a slice started during tracking");
    let ended = Instant::now();
    drop(tracking);
    let started = rx.recv_timeout(Duration::from_secs(10)).unwrap();
    assert!(started >= ended);
    mapper.join().unwrap();
    let s = t.stats();
    assert_eq!((s.slices, s.yielded_out), (1, 0));
    assert!(s.waited_s >= 0.1, "{s:?}");
}

/// Under tracking that never pauses, a slice starts after `max_yield` anyway.
#[test]
fn tracking_slows_mapping_but_never_stops_it() {
    let t = turns(1, 50.0);
    let _tracking = t.tracking();
    let t0 = Instant::now();
    let turn = t.mapping();
    let waited = turn.waited();
    drop(turn);
    assert!(waited >= Duration::from_millis(50), "{waited:?}");
    assert!(t0.elapsed() < Duration::from_secs(5));
    assert_eq!(t.stats().yielded_out, 1);
}

/// Slices start in the order they asked, one at a time; with two mappers asking again after
/// each slice, their slices alternate.
#[test]
fn slices_take_turns_in_order() {
    let t = turns(1, 50.0);
    let first = t.mapping();
    let order = Arc::new(Mutex::new(Vec::new()));
    let mut threads = Vec::new();
    for id in 0..2 {
        let (mine, order) = (t.clone(), order.clone());
        threads.push(std::thread::spawn(move || {
            for _ in 0..6 {
                let turn = mine.mapping();
                // One slice at a time.
                assert_eq!(mine.lock().mapping, 1);
                order.lock().unwrap().push(id);
                std::thread::sleep(Duration::from_millis(15));
                drop(turn);
            }
        }));
        // Mapper 0 asks first.
        until_waiting(&t, id + 1);
    }
    drop(first);
    for th in threads {
        th.join().unwrap();
    }
    let order = order.lock().unwrap().clone();
    assert_eq!(order.len(), 12);
    assert_eq!(order[0], 0, "{order:?}");
    assert!(
        order.windows(2).all(|w| w[0] != w[1]),
        "slices did not alternate: {order:?}"
    );
    assert_eq!(t.stats().slices, 13);
}

/// `mapping_slices` slices may run at once.
#[test]
fn several_slices_when_configured() {
    let t = turns(2, 50.0);
    let a = t.mapping();
    let (tx, rx) = mpsc::channel();
    let t2 = t.clone();
    let th = std::thread::spawn(move || {
        let _b = t2.mapping();
        tx.send(()).unwrap();
    });
    rx.recv_timeout(Duration::from_secs(10))
        .expect("a second slice starts beside the first");
    drop(a);
    th.join().unwrap();
}
