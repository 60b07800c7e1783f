//! Who is on the other end of a monitor connection: on loopback, the uid that owns the client's
//! socket, read from the kernel's socket tables (`/proc/net/tcp`, `/proc/net/tcp6`: the row
//! whose local end is the client's address and whose remote end is the monitor's). Off loopback
//! nobody is identified (and so nobody may write).

use std::net::{IpAddr, Ipv4Addr, Ipv6Addr, SocketAddr};

/// A client of the monitor, as far as the kernel tells.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Peer {
    /// The client's address.
    pub addr: SocketAddr,
    /// The uid owning the client's socket (loopback only; `None` when unknown).
    pub uid: Option<u32>,
}

impl Peer {
    /// The peer of a connection from `addr` to the monitor's `local` address.
    pub fn identify(addr: SocketAddr, local: SocketAddr) -> Self {
        let uid = if addr.ip().is_loopback() || is_mapped_loopback(addr.ip()) {
            socket_owner(addr, local)
        } else {
            None
        };
        Self { addr, uid }
    }

    /// `value[1]` of a `MonitorRequestRefused` or `MonitorRequestTaken` event: the address as
    /// [`wmr_shared_types::pack_ipv4_endpoint`].
    pub fn packed_ipv4(&self) -> f64 {
        wmr_shared_types::pack_ipv4_endpoint(self.addr)
    }
}

fn is_mapped_loopback(ip: IpAddr) -> bool {
    match ip {
        IpAddr::V6(v6) => v6.to_ipv4_mapped().is_some_and(|v4| v4.is_loopback()),
        IpAddr::V4(_) => false,
    }
}

/// The uid owning the socket whose local end is `client` and remote end `server`, from the
/// kernel's tables; `None` when no row matches or the tables cannot be read.
pub fn socket_owner(client: SocketAddr, server: SocketAddr) -> Option<u32> {
    ["/proc/net/tcp", "/proc/net/tcp6"]
        .into_iter()
        .filter_map(|path| std::fs::read_to_string(path).ok())
        .find_map(|table| owner_in_table(&table, client, server))
}

/// [`socket_owner`] in the text of one table.
pub fn owner_in_table(table: &str, client: SocketAddr, server: SocketAddr) -> Option<u32> {
    table.lines().skip(1).find_map(|line| {
        let fields: Vec<&str> = line.split_whitespace().collect();
        let (local, remote, uid) = (fields.get(1)?, fields.get(2)?, fields.get(7)?);
        let same = |text: &str, want: SocketAddr| {
            parse_endpoint(text).is_some_and(|got| same_endpoint(got, want))
        };
        (same(local, client) && same(remote, server))
            .then(|| uid.parse().ok())
            .flatten()
    })
}

/// Two endpoints equal, an IPv4-mapped IPv6 address counting as its IPv4 address.
fn same_endpoint(a: SocketAddr, b: SocketAddr) -> bool {
    let canonical = |ip: IpAddr| match ip {
        IpAddr::V6(v6) => v6.to_ipv4_mapped().map_or(IpAddr::V6(v6), IpAddr::V4),
        v4 => v4,
    };
    a.port() == b.port() && canonical(a.ip()) == canonical(b.ip())
}

/// An endpoint as the kernel writes it: `0100007F:1F90` (IPv4: the address as one 32-bit word
/// in the machine's byte order) or 32 hex digits (IPv6: four such words), a colon, the port.
fn parse_endpoint(text: &str) -> Option<SocketAddr> {
    let (ip, port) = text.split_once(':')?;
    let port = u16::from_str_radix(port, 16).ok()?;
    let word = |i: usize| -> Option<[u8; 4]> {
        let hex = ip.get(8 * i..8 * i + 8)?;
        Some(u32::from_str_radix(hex, 16).ok()?.to_ne_bytes())
    };
    let ip = match ip.len() {
        8 => IpAddr::V4(Ipv4Addr::from(word(0)?)),
        32 => {
            let mut bytes = [0u8; 16];
            for i in 0..4 {
                bytes[4 * i..4 * i + 4].copy_from_slice(&word(i)?);
            }
            IpAddr::V6(Ipv6Addr::from(bytes))
        }
        _ => return None,
    };
    Some(SocketAddr::new(ip, port))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_kernel_tables_name_the_owner_of_a_loopback_client() {
        // A real table's shape (little-endian machine): 127.0.0.1:40522 -> 127.0.0.1:8765,
        // owned by uid 65534, and the listener row.
        let table = "  sl  local_address rem_address   st tx_queue rx_queue tr tm->when retrnsmt   uid  timeout inode\n\
            0: 0100007F:223D 00000000:0000 0A 00000000:00000000 00:00000000 00000000     0        0 1 1 0 100 0 0 10 0\n\
            1: 0100007F:9E4A 0100007F:223D 01 00000000:00000000 00:00000000 00000000 65534        0 2 1 0 20 4 30 10 -1\n";
        if cfg!(target_endian = "little") {
            let client: SocketAddr = "127.0.0.1:40522".parse().unwrap();
            let server: SocketAddr = "127.0.0.1:8765".parse().unwrap();
            assert_eq!(owner_in_table(table, client, server), Some(65534));
            let other: SocketAddr = "127.0.0.1:40523".parse().unwrap();
            assert_eq!(owner_in_table(table, other, server), None);
        }
        let v6 = "00000000000000000000000001000000:1F90";
        assert_eq!(
            parse_endpoint(v6).map(|a| a.port()),
            Some(8080),
            "an IPv6 row parses"
        );
        assert_eq!(parse_endpoint("zz:1"), None);
    }

    #[test]
    fn this_process_own_connection_is_found_with_its_uid() {
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let server = listener.local_addr().unwrap();
        let client = std::net::TcpStream::connect(server).unwrap();
        let (_accepted, peer_addr) = listener.accept().unwrap();
        assert_eq!(peer_addr, client.local_addr().unwrap());
        let peer = Peer::identify(peer_addr, server);
        // SAFETY: geteuid has no preconditions and cannot fail.
        let me = unsafe { libc::geteuid() };
        assert_eq!(peer.uid, Some(me));
        let packed = peer.packed_ipv4() as u64;
        assert_eq!(packed >> 16, 0x7f00_0001);
        assert_eq!(packed & 0xffff, u64::from(peer_addr.port()));
    }
}
