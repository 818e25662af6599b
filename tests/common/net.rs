//! Hosts for the tests that need more than one: each a Linux network namespace with one
//! interface (`eth0`, 10.231.0.N/24) cabled by a veth pair to a bridge in a "switch"
//! namespace of its own. Nothing is added to the test's own namespace, and the switch has no
//! link out, so the traffic between the hosts never leaves them. Pulling a host's cable
//! ([`Hosts::partition`]) drops its packets both ways, as a dead switch port does, until
//! [`Hosts::heal`]. Needs root and iproute2 (CI runs as root).
//!
//! A host's outgoing link can be slowed to a rate ([`Hosts::limit`], a token bucket). Delays
//! and loss are not here: the kernel of these machines has no `netem` queueing discipline
//! (`tc qdisc add ... netem` says "Specified qdisc kind is unknown").

use std::process::Command;

/// A set of hosts on one switch, removed when dropped (with whatever still runs in them
/// cut off: stop their processes first).
pub struct Hosts {
    /// The namespace names' common start: `g2a-<pid>-<n>`.
    prefix: String,
    names: Vec<String>,
}

/// Runs `ip args`, panicking with what it said when it fails.
fn ip(args: &[&str]) {
    let out = Command::new("ip")
        .args(args)
        .output()
        .unwrap_or_else(|e| panic!("these tests run hosts in Linux network namespaces and need iproute2's `ip`: {e}"));
    assert!(
        out.status.success(),
        "`ip {}` failed: {}\nthese tests run hosts in Linux network namespaces, which needs root (CI runs as root)",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr).trim()
    );
}

impl Hosts {
    /// Hosts named `names`, the first at 10.231.0.1, the next at .2 and so on.
    pub fn new(names: &[&str]) -> Self {
        use std::sync::atomic::{AtomicU32, Ordering};
        static NEXT: AtomicU32 = AtomicU32::new(0);
        remove_orphans();
        let prefix = format!("g2a-{}-{}", std::process::id(), NEXT.fetch_add(1, Ordering::Relaxed));
        let hosts = Hosts { prefix, names: names.iter().map(|n| n.to_string()).collect() };
        let sw = hosts.switch();
        ip(&["netns", "add", &sw]);
        ip(&["-n", &sw, "link", "set", "lo", "up"]);
        ip(&["-n", &sw, "link", "add", "br0", "type", "bridge"]);
        ip(&["-n", &sw, "link", "set", "br0", "up"]);
        for (i, name) in names.iter().enumerate() {
            let ns = hosts.namespace(name);
            let port = format!("v{i}");
            ip(&["netns", "add", &ns]);
            ip(&["-n", &sw, "link", "add", &port, "type", "veth", "peer", "name", "eth0", "netns", &ns]);
            ip(&["-n", &sw, "link", "set", &port, "master", "br0", "up"]);
            ip(&["-n", &ns, "addr", "add", &format!("{}/24", hosts.addr(name)), "dev", "eth0"]);
            ip(&["-n", &ns, "link", "set", "eth0", "up"]);
            ip(&["-n", &ns, "link", "set", "lo", "up"]);
        }
        hosts
    }

    fn switch(&self) -> String {
        format!("{}-sw", self.prefix)
    }

    fn index(&self, host: &str) -> usize {
        self.names.iter().position(|n| n == host).unwrap_or_else(|| panic!("no host `{host}` in {:?}", self.names))
    }

    /// The namespace of `host`.
    pub fn namespace(&self, host: &str) -> String {
        format!("{}-h{}", self.prefix, self.index(host))
    }

    /// The address of `host` on the switch.
    pub fn addr(&self, host: &str) -> String {
        format!("10.231.0.{}", self.index(host) + 1)
    }

    /// `program` to run on `host` (`ip netns exec` execs it: the child's pid is the
    /// program's, so signals reach it).
    pub fn command(&self, host: &str, program: impl AsRef<std::ffi::OsStr>) -> Command {
        let mut cmd = Command::new("ip");
        cmd.args(["netns", "exec", &self.namespace(host)]).arg(program);
        cmd
    }

    /// Pulls `host`'s cable: its switch port goes down, and every packet to or from it is
    /// lost until [`Hosts::heal`].
    pub fn partition(&self, host: &str) {
        ip(&["-n", &self.switch(), "link", "set", &format!("v{}", self.index(host)), "down"]);
    }

    /// Limits what `host` sends to `rate` (`tc` units: `40mbit`), as a slow uplink does.
    pub fn limit(&self, host: &str, rate: &str) {
        let out = self
            .command(host, "tc")
            .args(["qdisc", "replace", "dev", "eth0", "root", "tbf", "rate", rate, "burst", "64kb", "latency", "200ms"])
            .output()
            .expect("tc (iproute2)");
        assert!(out.status.success(), "limiting {host} to {rate}: {}", String::from_utf8_lossy(&out.stderr).trim());
    }

    /// Lifts [`Hosts::limit`] from `host`.
    pub fn unlimit(&self, host: &str) {
        let out = self.command(host, "tc").args(["qdisc", "del", "dev", "eth0", "root"]).output().expect("tc");
        assert!(out.status.success(), "unlimiting {host}: {}", String::from_utf8_lossy(&out.stderr).trim());
    }

    /// Plugs `host`'s cable back in.
    pub fn heal(&self, host: &str) {
        ip(&["-n", &self.switch(), "link", "set", &format!("v{}", self.index(host)), "up"]);
    }
}

impl Drop for Hosts {
    fn drop(&mut self) {
        for name in &self.names {
            let _ = Command::new("ip").args(["netns", "del", &self.namespace(name)]).status();
        }
        let _ = Command::new("ip").args(["netns", "del", &self.switch()]).status();
    }
}

/// Deletes the namespaces of test processes that died without dropping their hosts.
fn remove_orphans() {
    let Ok(out) = Command::new("ip").args(["netns", "list"]).output() else { return };
    for line in String::from_utf8_lossy(&out.stdout).lines() {
        let name = line.split_whitespace().next().unwrap_or("");
        let pid = name.strip_prefix("g2a-").and_then(|r| r.split('-').next()).and_then(|p| p.parse::<u32>().ok());
        if let Some(pid) = pid
            && !std::path::Path::new(&format!("/proc/{pid}")).exists()
        {
            let _ = Command::new("ip").args(["netns", "del", name]).status();
        }
    }
}
