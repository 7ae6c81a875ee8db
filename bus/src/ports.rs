//! Free loopback ports for the processes a command or test starts itself (a demo's routers and
//! metrics endpoints, a benchmark's peers).
//!
//! Asking the kernel for port 0 and handing the number on is racy in a way that bites: the port
//! comes from the ephemeral range, the same range every outgoing connection takes its source port
//! from. Between the check and the child's bind, a client retrying its connect (a Zenoh session
//! waiting for its router, say) can be given that very port as its source, or even connect to
//! itself on it, and the child's listener then fails with "address in use". So the ports here are
//! taken from *below* the ephemeral range, where the kernel never assigns source ports, and
//! checked free by binding them.

use std::net::{Ipv4Addr, TcpListener};
use std::sync::atomic::{AtomicU64, Ordering};

/// Where the search starts: above the registered services most machines run.
const LOWEST: u16 = 20_000;
/// Linux's default ephemeral range, for when it cannot be read.
const DEFAULT_EPHEMERAL: (u16, u16) = (32_768, 60_999);

/// The kernel's ephemeral port range (Linux's `ip_local_port_range`).
fn ephemeral_range() -> (u16, u16) {
    std::fs::read_to_string("/proc/sys/net/ipv4/ip_local_port_range")
        .ok()
        .and_then(|text| {
            let mut fields = text.split_whitespace().map(|f| f.parse::<u16>().ok());
            Some((fields.next()??, fields.next()??))
        })
        .filter(|(low, high)| low <= high)
        .unwrap_or(DEFAULT_EPHEMERAL)
}

/// The ports outside the ephemeral range to choose from, as (first, count): below it if there is
/// room, else above it.
fn candidates(n: u16) -> Option<(u16, u16)> {
    let (low, high) = ephemeral_range();
    if low > LOWEST && low - LOWEST > n {
        Some((LOWEST, low - LOWEST - n))
    } else {
        let first = high.checked_add(1)?.max(LOWEST);
        let count = (u16::MAX - first).checked_sub(n)?;
        (count > 0).then_some((first, count))
    }
}

/// A different starting point for each call, in this process and across processes, so that
/// tests running side by side do not all probe the same ports first.
fn spread() -> u64 {
    static CALLS: AtomicU64 = AtomicU64::new(0);
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.subsec_nanos().into());
    let mut x = nanos
        ^ (u64::from(std::process::id()) << 32)
        ^ CALLS
            .fetch_add(1, Ordering::Relaxed)
            .wrapping_mul(0x9e37_79b9_7f4a_7c15);
    // splitmix64's finaliser.
    x = (x ^ (x >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    x ^ (x >> 31)
}

/// A port `p` such that `p..p + n` are all free on 127.0.0.1 now and lie outside the kernel's
/// ephemeral range (see the module's comment). An error only when every candidate is taken.
pub fn free_loopback_ports(n: u16) -> std::io::Result<u16> {
    let n = n.max(1);
    let (first, count) = candidates(n).ok_or_else(|| {
        std::io::Error::other(format!(
            "no room for {n} ports outside the ephemeral range {:?}",
            ephemeral_range()
        ))
    })?;
    let start = (spread() % u64::from(count)) as u16;
    first_free(first, count, start, n).ok_or_else(|| {
        std::io::Error::new(
            std::io::ErrorKind::AddrInUse,
            format!(
                "every port from {first} to {} is in use",
                first + count + n - 1
            ),
        )
    })
}

/// The first `base` of `first..first + count`, probed from `first + start` on and wrapping
/// round, whose `base..base + n` all bind on 127.0.0.1.
fn first_free(first: u16, count: u16, start: u16, n: u16) -> Option<u16> {
    (0..count)
        .map(|step| first + ((u32::from(start) + u32::from(step)) % u32::from(count)) as u16)
        .find(|&base| (0..n).all(|k| TcpListener::bind((Ipv4Addr::LOCALHOST, base + k)).is_ok()))
}

/// One free loopback port outside the ephemeral range.
pub fn free_loopback_port() -> std::io::Result<u16> {
    free_loopback_ports(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ports_are_free_outside_the_ephemeral_range_and_differ_between_calls() {
        let (low, high) = ephemeral_range();
        let mut seen = std::collections::HashSet::new();
        for _ in 0..20 {
            let base = free_loopback_ports(3).unwrap();
            for p in base..base + 3 {
                assert!(!(low..=high).contains(&p), "{p} in {low}..={high}");
                // Free: it binds.
                TcpListener::bind((Ipv4Addr::LOCALHOST, p)).unwrap();
            }
            seen.insert(base);
        }
        assert!(seen.len() > 15, "{seen:?}");
    }

    #[test]
    fn a_port_in_use_is_skipped() {
        let port = free_loopback_port().unwrap();
        let _held = TcpListener::bind((Ipv4Addr::LOCALHOST, port)).unwrap();
        // Probing from the held port on: the next free one, never the held one.
        let found = first_free(port, 100, 0, 1).unwrap();
        assert!(found > port && found < port + 100, "{found} after {port}");
        // A range of two that would include it starts after it.
        let found = first_free(port - 1, 100, 0, 2).unwrap();
        assert!(found > port, "{found} around {port}");
    }
}
