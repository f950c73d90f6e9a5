//! Test hosts on one machine: network namespaces joined by a veth pair (`ip netns`,
//! iproute2, root). `skein bench bridge` and the two-host tests run a worker host in
//! one, so that its traffic crosses a real network link that can be cut.

use std::path::{Path, PathBuf};
use std::process::Command;

/// A veth pair from side A (the current namespace, or a namespace of its own) to a
/// namespace B. Both namespaces go when it drops (and the veth with them).
#[derive(Debug)]
pub struct VethPair {
    /// Side A's namespace (`None`: the one this process runs in).
    pub ns_a: Option<String>,
    /// Side B's namespace.
    pub ns_b: String,
    /// Side A's end of the veth.
    pub veth_a: String,
    /// Side B's end.
    pub veth_b: String,
    /// Side A's address.
    pub ip_a: String,
    /// Side B's address.
    pub ip_b: String,
}

/// Runs `ip ARGS`; its error output on failure.
pub fn ip(args: &[&str]) -> Result<(), String> {
    let out = Command::new("ip").args(args).output().map_err(|e| format!("ip {}: {e}", args.join(" ")))?;
    if out.status.success() {
        Ok(())
    } else {
        Err(format!("ip {}: {}", args.join(" "), String::from_utf8_lossy(&out.stderr).trim()))
    }
}

impl VethPair {
    /// Creates the namespaces and the link, up, with /24 addresses unique to this
    /// process and `tag` (a short word: interface names have at most 15 bytes).
    pub fn create(tag: &str, a_in_namespace: bool) -> Result<Self, String> {
        let id = std::process::id() % 100_000;
        let net = format!("10.{}.{}", 100 + id % 100, (id / 100) % 250);
        let mut p = VethPair {
            ns_a: None,
            ns_b: format!("sk{tag}b{id}"),
            veth_a: format!("v{tag}a{id}"),
            veth_b: format!("v{tag}b{id}"),
            ip_a: format!("{net}.1"),
            ip_b: format!("{net}.2"),
        };
        let veth_b = p.veth_b.clone();
        ip(&["netns", "add", &p.ns_b])?;
        if a_in_namespace {
            let a = format!("sk{tag}a{id}");
            ip(&["netns", "add", &a])?;
            p.ns_a = Some(a);
        }
        ip(&["link", "add", &p.veth_a, "type", "veth", "peer", "name", &veth_b])?;
        if let Some(a) = &p.ns_a {
            ip(&["link", "set", &p.veth_a, "netns", a])?;
        }
        ip(&["link", "set", &veth_b, "netns", &p.ns_b])?;
        p.on_a(&["addr", "add", &format!("{}/24", p.ip_a), "dev", &p.veth_a])?;
        ip(&["-n", &p.ns_b, "addr", "add", &format!("{}/24", p.ip_b), "dev", &veth_b])?;
        p.on_a(&["link", "set", &p.veth_a, "up"])?;
        ip(&["-n", &p.ns_b, "link", "set", &veth_b, "up"])?;
        ip(&["-n", &p.ns_b, "link", "set", "lo", "up"])?;
        if p.ns_a.is_some() {
            p.on_a(&["link", "set", "lo", "up"])?;
        }
        Ok(p)
    }

    fn on_a(&self, args: &[&str]) -> Result<(), String> {
        match &self.ns_a {
            Some(a) => ip(&[&["-n", a.as_str()], args].concat()),
            None => ip(args),
        }
    }

    /// `program` to run on side A (`on_a`) or B, in the side's namespace.
    pub fn command(&self, on_a: bool, program: &Path) -> Command {
        let ns = if on_a { self.ns_a.as_deref() } else { Some(self.ns_b.as_str()) };
        match ns {
            Some(ns) => {
                let mut c = Command::new("ip");
                c.args(["netns", "exec", ns]).arg(program);
                c
            }
            None => Command::new(program),
        }
    }

    /// Adds `ms` milliseconds of latency to what leaves each end of the link (`tc
    /// netem`, iproute2): a round trip gains twice that.
    pub fn delay(&self, ms: f64) -> Result<(), String> {
        let d = format!("{ms}ms");
        let tc = |ns: Option<&str>, dev: &str| {
            let mut c = match ns {
                Some(ns) => {
                    let mut c = Command::new("ip");
                    c.args(["netns", "exec", ns, "tc"]);
                    c
                }
                None => Command::new("tc"),
            };
            let out = c.args(["qdisc", "add", "dev", dev, "root", "netem", "delay", &d]).output();
            match out {
                Ok(o) if o.status.success() => Ok(()),
                Ok(o) => Err(format!(
                    "tc qdisc add dev {dev} root netem delay {d}: {}",
                    String::from_utf8_lossy(&o.stderr).trim()
                )),
                Err(e) => Err(format!("tc: {e}")),
            }
        };
        tc(self.ns_a.as_deref(), &self.veth_a)?;
        tc(Some(&self.ns_b), &self.veth_b)
    }

    /// Brings side A's end of the link down (a cut) or up again.
    pub fn set_link(&self, up: bool) -> Result<(), String> {
        self.on_a(&["link", "set", &self.veth_a, if up { "up" } else { "down" }])
    }
}

impl Drop for VethPair {
    fn drop(&mut self) {
        let _ = ip(&["netns", "del", &self.ns_b]);
        match &self.ns_a {
            Some(a) => {
                let _ = ip(&["netns", "del", a]);
            }
            None => {
                let _ = ip(&["link", "del", &self.veth_a]);
            }
        }
    }
}

/// Makes `dir` a host directory: processes started in it use their own iceoryx2 root
/// and file prefix (iceoryx2 reads `config/iceoryx2.toml` of the working directory), so
/// shared memory cannot carry data between hosts on one machine.
pub fn iceoryx2_host_dir(dir: &Path, name: &str) -> std::io::Result<()> {
    std::fs::create_dir_all(dir.join("config"))?;
    let tag = format!("{name}{}", std::process::id());
    let root = iceoryx2_host_root(name);
    let toml = format!("[global]\nroot-path = \"{}/\"\nprefix = \"sk{tag}_\"\n", root.display());
    std::fs::write(dir.join("config/iceoryx2.toml"), toml)
}

/// The iceoryx2 root of the host directories named `name` that this process makes
/// (outside them: iceoryx2 wants a short absolute path); remove it once their processes
/// have ended.
pub fn iceoryx2_host_root(name: &str) -> PathBuf {
    PathBuf::from(format!("/tmp/skein-iox-{name}{}", std::process::id()))
}
