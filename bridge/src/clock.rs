//! One clock for the latency figures of a run split across hosts. Every stamp's `sent` is
//! its sender's `CLOCK_MONOTONIC`, and machines' monotonic clocks are unrelated (each counts
//! from its own boot). The coordinator's part answers clock queries with its clock; every other
//! part estimates the offset between the two (the reply with the shortest round trip, its
//! time taken as the middle of that round trip) every few seconds, and its bridge moves the
//! `sent` of what it exports onto the coordinator host's clock and of what it imports onto
//! its own. Only `sent` moves: steps, and everything a run decides, are untouched.

use anyhow::{Result, anyhow};
use shared::clock::monotonic_ns;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicI64, Ordering};
use std::time::Duration;
use zenoh::Wait;
use zenoh::query::Queryable;

/// Queries per estimate.
const PINGS: usize = 16;
/// How often the offset is estimated again (monotonic clocks drift by some µs per second).
const EVERY: Duration = Duration::from_secs(5);

fn key(instance: &str) -> String {
    format!("hexapod/{instance}/clock")
}

/// The coordinator's part: answers with its clock.
pub fn answer(session: &zenoh::Session, instance: &str) -> Result<Queryable<()>> {
    session
        .declare_queryable(key(instance))
        .callback(|q| {
            let now = monotonic_ns().to_le_bytes();
            if let Err(e) = q.reply(q.key_expr().clone(), now.to_vec()).wait() {
                tracing::warn!("answering a clock query: {e}");
            }
        })
        .wait()
        .map_err(|e| anyhow!("declaring {}: {e}", key(instance)))
}

/// One query: (sent, the hub's clock in the reply, received), local times in ns.
type Ping = (u64, u64, u64);

/// The hub's clock minus this host's, from the ping with the shortest round trip, and that
/// round trip; `None` without pings.
pub fn offset(pings: &[Ping]) -> Option<(i64, u64)> {
    let &(sent, hub, received) = pings.iter().min_by_key(|(s, _, r)| r.saturating_sub(*s))?;
    let middle = sent as i128 + (received as i128 - sent as i128) / 2;
    Some(((hub as i128 - middle) as i64, received.saturating_sub(sent)))
}

fn ping(session: &zenoh::Session, key: &str) -> Result<Ping> {
    let sent = monotonic_ns();
    let replies = session
        .get(key)
        .timeout(Duration::from_secs(1))
        .wait()
        .map_err(|e| anyhow!("{key}: {e}"))?;
    let reply = replies.recv().map_err(|_| anyhow!("{key}: no answer"))?;
    let received = monotonic_ns();
    let sample = reply
        .result()
        .map_err(|_| anyhow!("{key}: an error reply"))?;
    let bytes = sample.payload().to_bytes();
    let hub = u64::from_le_bytes(
        bytes[..]
            .try_into()
            .map_err(|_| anyhow!("{key}: a reply of {} bytes", bytes.len()))?,
    );
    Ok((sent, hub, received))
}

/// Another part: estimates the offset on a thread of its own until `done`, storing it in the
/// returned cell (0 until the first estimate).
pub fn follow(
    session: zenoh::Session,
    instance: &str,
    done: Arc<AtomicBool>,
) -> Result<Arc<AtomicI64>> {
    let cell = Arc::new(AtomicI64::new(0));
    let (key, out) = (key(instance), Arc::clone(&cell));
    std::thread::Builder::new()
        .name("clock".into())
        .spawn(move || {
            let mut said = false;
            while !done.load(Ordering::Relaxed) {
                let pings: Vec<Ping> = (0..PINGS)
                    .filter_map(|_| ping(&session, &key).ok())
                    .collect();
                if let Some((offset, rtt)) = offset(&pings) {
                    out.store(offset, Ordering::Relaxed);
                    if !said {
                        tracing::info!(
                            offset_us = offset / 1000,
                            round_trip_us = rtt / 1000,
                            "clock of the coordinator's host"
                        );
                        said = true;
                    }
                }
                let next = std::time::Instant::now()
                    + if said {
                        EVERY
                    } else {
                        Duration::from_millis(50)
                    };
                while std::time::Instant::now() < next && !done.load(Ordering::Relaxed) {
                    std::thread::sleep(Duration::from_millis(50));
                }
            }
        })?;
    Ok(cell)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_offset_comes_from_the_quickest_round_trip() {
        // The hub's clock is 1 000 000 ns ahead; the second ping was delayed on the way back.
        let pings = [
            (100, 1_000_150, 200),
            (300, 1_000_350, 900),
            (1000, 1_001_040, 1080),
        ];
        assert_eq!(offset(&pings), Some((1_000_000, 80)));
        // A hub behind this host.
        assert_eq!(offset(&[(5_000, 1_000, 5_010)]), Some((-4_005, 10)));
        assert_eq!(offset(&[]), None);
    }
}
