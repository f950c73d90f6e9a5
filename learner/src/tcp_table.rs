//! The kernel's table of this network namespace's TCP sockets (`/proc/net/tcp` and
//! `/proc/net/tcp6`), read to name the peer of a connection that one of this process's
//! listeners has just closed. Zenoh's TLS listener refuses a failed handshake with a
//! warning that drops the peer's address (tls-listener's error carries it, zenoh logs
//! only the error's text) and offers no hook, so the bridge asks the kernel instead:
//! the refused connection is the newest one on a listening port of this process that is
//! closing (FIN-WAIT, CLOSE-WAIT, LAST-ACK, TIME-WAIT) and has not been named before.
//!
//! A best reading of the kernel's table, not zenoh's word:
//! - where the peer had already sent more (TLS 1.3 lets a client send data right after
//!   its own Finished), the kernel answers the close with a reset and forgets the
//!   connection at once, and there is nobody to name (measured on a veth pair: a peer
//!   retrying with another run's certificate was named in about 1 refusal of 3);
//! - where another connection on that port closes at the same moment (a worker host
//!   that leaves as a stranger is refused), the newest of the two is named.

use std::collections::HashSet;
use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr};

/// TCP states (include/net/tcp_states.h) as the table prints them.
const FIN_WAIT1: u8 = 0x04;
const FIN_WAIT2: u8 = 0x05;
const TIME_WAIT: u8 = 0x06;
const CLOSE: u8 = 0x07;
const CLOSE_WAIT: u8 = 0x08;
const LAST_ACK: u8 = 0x09;
const LISTEN: u8 = 0x0A;
const CLOSING: u8 = 0x0B;

/// One row of the table.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Socket {
    /// This end.
    pub local: SocketAddr,
    /// The other end (unspecified for a listener).
    pub remote: SocketAddr,
    /// The TCP state, as the kernel numbers it.
    pub state: u8,
    /// Clock ticks (1/100 s) left on the socket's timer: for a TIME-WAIT socket, what is
    /// left of its 60 s, so the newest has the most.
    pub timer_left: u64,
    /// The socket's inode (0 for one no process holds any more).
    pub inode: u64,
}

/// An address as the table prints it: the IP as native-endian 32-bit words in hex
/// (`0100007F` is 127.0.0.1 on x86), a colon, the port in hex.
fn parse_addr(text: &str) -> Option<SocketAddr> {
    let (ip, port) = text.split_once(':')?;
    let port = u16::from_str_radix(port, 16).ok()?;
    let word = |i: usize| ip.get(8 * i..8 * i + 8).and_then(|w| u32::from_str_radix(w, 16).ok()).map(u32::to_ne_bytes);
    let ip = match ip.len() {
        8 => IpAddr::V4(Ipv4Addr::from(word(0)?)),
        32 => {
            let mut bytes = [0u8; 16];
            for i in 0..4 {
                bytes[4 * i..4 * i + 4].copy_from_slice(&word(i)?);
            }
            let v6 = Ipv6Addr::from(bytes);
            // A dual-stack listener's IPv4 peers show as ::ffff:a.b.c.d.
            v6.to_ipv4_mapped().map_or(IpAddr::V6(v6), IpAddr::V4)
        }
        _ => return None,
    };
    Some(SocketAddr::new(ip, port))
}

/// One data row (`sl local remote st tx:rx tr:when retrnsmt uid timeout inode ...`).
fn parse_row(line: &str) -> Option<Socket> {
    let f: Vec<&str> = line.split_whitespace().collect();
    let timer_left = f.get(5)?.split_once(':').and_then(|(_, w)| u64::from_str_radix(w, 16).ok())?;
    Some(Socket {
        local: parse_addr(f.get(1)?)?,
        remote: parse_addr(f.get(2)?)?,
        state: u8::from_str_radix(f.get(3)?, 16).ok()?,
        timer_left,
        inode: f.get(9)?.parse().ok()?,
    })
}

/// Every row of a table's text (its header line skipped).
pub fn parse(text: &str) -> Vec<Socket> {
    text.lines().skip(1).filter_map(parse_row).collect()
}

/// This namespace's TCP sockets, IPv4 and IPv6 (a table that cannot be read gives none).
pub fn read() -> Vec<Socket> {
    ["/proc/net/tcp", "/proc/net/tcp6"]
        .iter()
        .flat_map(|p| parse(&std::fs::read_to_string(p).unwrap_or_default()))
        .collect()
}

/// The inodes of the sockets this process holds (`/proc/self/fd/N -> socket:[inode]`).
pub fn own_inodes() -> HashSet<u64> {
    let Ok(dir) = std::fs::read_dir("/proc/self/fd") else { return HashSet::new() };
    dir.filter_map(|e| std::fs::read_link(e.ok()?.path()).ok())
        .filter_map(|l| l.to_str()?.strip_prefix("socket:[")?.strip_suffix(']')?.parse().ok())
        .collect()
}

/// The peer of the newest closing connection on a port that a listener among `own`
/// (inodes) listens on, leaving out the peers in `named`: states just entered first
/// (FIN-WAIT, CLOSE-WAIT, LAST-ACK, CLOSING), then TIME-WAIT by the time it has left.
pub fn newest_closed_peer(table: &[Socket], own: &HashSet<u64>, named: &HashSet<SocketAddr>) -> Option<SocketAddr> {
    let ports: HashSet<u16> =
        table.iter().filter(|s| s.state == LISTEN && own.contains(&s.inode)).map(|s| s.local.port()).collect();
    table
        .iter()
        .filter(|s| ports.contains(&s.local.port()) && !named.contains(&s.remote))
        .filter_map(|s| {
            let fresh = match s.state {
                FIN_WAIT1 | FIN_WAIT2 | CLOSE | CLOSE_WAIT | LAST_ACK | CLOSING => 1,
                TIME_WAIT => 0,
                _ => return None,
            };
            Some(((fresh, s.timer_left), s.remote))
        })
        .max_by_key(|&(rank, _)| rank)
        .map(|(_, peer)| peer)
}

/// The peer of the connection one of this process's listeners has just refused, as the
/// kernel's table shows it; each peer (address and port) is named once per process.
pub fn refused_peer() -> Option<SocketAddr> {
    static NAMED: std::sync::Mutex<Option<HashSet<SocketAddr>>> = std::sync::Mutex::new(None);
    let mut named = NAMED.lock().unwrap_or_else(|e| e.into_inner());
    let named = named.get_or_insert_with(HashSet::new);
    let peer = newest_closed_peer(&read(), &own_inodes(), named)?;
    named.insert(peer);
    Some(peer)
}

#[cfg(test)]
mod tests {
    use super::*;

    const TCP: &str = "  sl  local_address rem_address   st tx_queue rx_queue tr tm->when retrnsmt   uid  timeout inode
   0: 0100007F:1D17 00000000:0000 0A 00000000:00000000 00:00000000 00000000     0        0 4242 1 0 100 0 0 10 0
   1: 0100007F:1D17 0100007F:9C40 01 00000000:00000000 00:00000000 00000000     0        0 4300 1 0 20 4 30 10 -1
   2: 0100007F:1D17 0200000A:9C41 06 00000000:00000000 03:00000F00 00000000     0        0 0 3 0
   3: 0100007F:1D17 0300000A:9C42 06 00000000:00000000 03:00001700 00000000     0        0 0 3 0
   4: 0100007F:1F90 0400000A:9C43 05 00000000:00000000 00:00000000 00000000     0        0 0 3 0
";

    #[test]
    fn rows_are_read_with_addresses_ports_states_and_timers() {
        let t = parse(TCP);
        assert_eq!(t.len(), 5);
        assert_eq!(t[0].local, "127.0.0.1:7447".parse().unwrap());
        assert_eq!((t[0].state, t[0].inode), (LISTEN, 4242));
        assert_eq!(t[1].remote, "127.0.0.1:40000".parse().unwrap());
        assert_eq!((t[3].state, t[3].timer_left), (TIME_WAIT, 0x1700));
        let v6 = "h\n 0: 0000000000000000FFFF00000100007F:1D17 0000000000000000FFFF00000200000A:9C41 06 0:0 03:00000010 0 0 0 0";
        let s = &parse(v6)[0];
        assert_eq!((s.local, s.remote), ("127.0.0.1:7447".parse().unwrap(), "10.0.0.2:40001".parse().unwrap()));
        assert!(parse("h\n garbage line\n").is_empty());
    }

    /// The newest closing peer on a port this process listens on, each once; never an
    /// established link, nor a port of another process's listener.
    #[test]
    fn the_newest_closing_peer_on_an_own_listening_port_is_named_once() {
        let t = parse(TCP);
        let own = HashSet::from([4242]);
        let mut named = HashSet::new();
        let first = newest_closed_peer(&t, &own, &named).unwrap();
        assert_eq!(first, "10.0.0.3:40002".parse().unwrap(), "the TIME-WAIT with the most time left");
        named.insert(first);
        let second = newest_closed_peer(&t, &own, &named).unwrap();
        assert_eq!(second, "10.0.0.2:40001".parse().unwrap());
        named.insert(second);
        assert_eq!(newest_closed_peer(&t, &own, &named), None, "the established link is never named");
        assert_eq!(newest_closed_peer(&t, &HashSet::new(), &HashSet::new()), None, "not this process's listener");
        // A socket just closed comes before any TIME-WAIT.
        let mut t2 = t.clone();
        t2[1].state = FIN_WAIT1;
        assert_eq!(newest_closed_peer(&t2, &own, &HashSet::new()), Some("127.0.0.1:40000".parse().unwrap()));
    }
}
