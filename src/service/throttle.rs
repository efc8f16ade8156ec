//! Bounds on what one client can make the server do per unit of time: log lines about refused
//! requests ([`LogThrottle`]) and session creations ([`RateLimiter`]).

use std::collections::HashMap;
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// At most `burst` log lines per `window`; the rest are counted and the count is reported
/// with the next line allowed, so that a flood of refused requests costs the log a few lines
/// while no refusal goes unaccounted.
pub struct LogThrottle {
    window: Duration,
    burst: u32,
    state: Mutex<ThrottleState>,
}

struct ThrottleState {
    window_start: Option<Instant>,
    lines: u32,
    suppressed: u64,
}

impl LogThrottle {
    pub const fn new(window: Duration, burst: u32) -> Self {
        Self {
            window,
            burst,
            state: Mutex::new(ThrottleState {
                window_start: None,
                lines: 0,
                suppressed: 0,
            }),
        }
    }

    /// `Some(lines suppressed since the last one written)` when a line may be written now.
    pub fn allow(&self) -> Option<u64> {
        self.allow_at(Instant::now())
    }

    fn allow_at(&self, now: Instant) -> Option<u64> {
        let mut s = self.state.lock().unwrap();
        if s.window_start
            .is_none_or(|t| now.duration_since(t) >= self.window)
        {
            s.window_start = Some(now);
            s.lines = 0;
        }
        if s.lines >= self.burst {
            s.suppressed += 1;
            return None;
        }
        s.lines += 1;
        Some(std::mem::take(&mut s.suppressed))
    }
}

/// A token bucket per client key: `burst` at once, then one every `1 / per_second` seconds.
/// Keys idle long enough to have a full bucket again are forgotten, so the map stays as small
/// as the set of clients that are active now.
pub struct RateLimiter {
    per_second: f64,
    burst: f64,
    buckets: Mutex<HashMap<String, (f64, Instant)>>,
}

impl RateLimiter {
    /// `per_second` must be positive (the CLI checks it).
    pub fn new(per_second: f64, burst: u32) -> Self {
        Self {
            per_second,
            burst: burst.max(1) as f64,
            buckets: Mutex::new(HashMap::new()),
        }
    }

    /// Takes one token of `key`'s bucket; `Err(seconds until the next one)` when it is empty.
    pub fn take(&self, key: &str) -> Result<(), f64> {
        self.take_at(key, Instant::now())
    }

    fn take_at(&self, key: &str, now: Instant) -> Result<(), f64> {
        let mut buckets = self.buckets.lock().unwrap();
        let refill = self.burst / self.per_second;
        if buckets.len() > 1024 {
            buckets.retain(|_, (_, t)| now.duration_since(*t).as_secs_f64() < refill);
        }
        let (tokens, at) = buckets.entry(key.to_string()).or_insert((self.burst, now));
        *tokens =
            (*tokens + now.duration_since(*at).as_secs_f64() * self.per_second).min(self.burst);
        *at = now;
        if *tokens >= 1.0 {
            *tokens -= 1.0;
            Ok(())
        } else {
            Err((1.0 - *tokens) / self.per_second)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_lines_are_bounded_per_window_and_the_rest_counted() {
        let t = LogThrottle::new(Duration::from_secs(10), 3);
        let t0 = Instant::now();
        let allowed: Vec<_> = (0..10).map(|_| t.allow_at(t0)).collect();
        assert_eq!(allowed[..3], [Some(0), Some(0), Some(0)]);
        assert!(allowed[3..].iter().all(Option::is_none));
        // The next window's first line reports the 7 left out.
        assert_eq!(t.allow_at(t0 + Duration::from_secs(11)), Some(7));
        assert_eq!(t.allow_at(t0 + Duration::from_secs(11)), Some(0));
    }

    #[test]
    fn buckets_allow_a_burst_then_the_rate_per_key() {
        let r = RateLimiter::new(2.0, 3);
        let t0 = Instant::now();
        for _ in 0..3 {
            assert!(r.take_at("a", t0).is_ok());
        }
        let wait = r.take_at("a", t0).unwrap_err();
        assert!((wait - 0.5).abs() < 1e-9, "{wait}");
        // Another client is not held up by the first.
        assert!(r.take_at("b", t0).is_ok());
        // Half a second later one more token.
        assert!(r.take_at("a", t0 + Duration::from_millis(500)).is_ok());
        assert!(r.take_at("a", t0 + Duration::from_millis(500)).is_err());
    }
}
