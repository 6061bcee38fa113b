//! What an `http.allowed_hosts` entry and a `Host` header may be: a name,
//! an address, either with a `:port`. Pure parsing, shared by the config's
//! validator and rheod's HTTP service (which answers only these hosts).

use std::net::IpAddr;

/// A host of the `Host` header or of rheod's `AllowedHosts`: a name (lower case,
/// no trailing dot) or an address.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum HostName {
    /// A name, lower case, without a trailing dot.
    Name(String),
    /// An IPv4 or IPv6 address.
    Ip(IpAddr),
}

/// `host`, `host:port`, `[v6]` or `[v6]:port` split into host and port;
/// `None` for what is none of them.
pub fn parse_host(text: &str) -> Option<(HostName, Option<u16>)> {
    let text = text.trim();
    let (host, port) = if let Some(rest) = text.strip_prefix('[') {
        let (v6, after) = rest.split_once(']')?;
        let ip: std::net::Ipv6Addr = v6.parse().ok()?;
        let port = match after {
            "" => None,
            p => Some(p.strip_prefix(':')?.parse().ok()?),
        };
        return Some((HostName::Ip(IpAddr::V6(ip)), port));
    } else {
        match text.rsplit_once(':') {
            Some((h, p)) => (h, Some(p.parse::<u16>().ok()?)),
            None => (text, None),
        }
    };
    if let Ok(ip) = host.parse::<std::net::Ipv4Addr>() {
        return Some((HostName::Ip(IpAddr::V4(ip)), port));
    }
    let name = host.strip_suffix('.').unwrap_or(host).to_ascii_lowercase();
    let ok = !name.is_empty()
        && name.len() <= 253
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'-' || b == b'.' || b == b'_');
    ok.then_some((HostName::Name(name), port))
}

/// Why an `http.allowed_hosts` entry cannot be used.
pub fn host_entry_problem(entry: &str) -> Option<String> {
    if entry == "*" || parse_host(entry).is_some() {
        None
    } else {
        Some(format!(
            "{entry:?} is not a host name, an address, either with a :port, or \"*\""
        ))
    }
}
