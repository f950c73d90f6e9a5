//! Mutual TLS on the links between hosts (the bridge's and the learner group's): a CA of
//! the run, a certificate per host signed by it, and zenoh's own TLS transport (rustls)
//! configured to demand one from every peer.
//!
//! A credentials directory holds `ca.pem` (the run's CA certificate), `host.pem` and
//! `host.key` (this host's certificate and its private key) and, on the learner's host
//! only, `ca.key` and `ca.name` (what issues more host certificates). Keys are written with
//! mode 0600, and a key that others can read is refused, as ssh does.
//!
//! Zenoh checks a peer's certificate chain when the link is made, and (with
//! `close_link_on_expiration`) closes a link when the peer's certificate expires. It
//! reads the files once, when the session opens: a CA file replaced on disk takes effect
//! at the next start of the bridge (or rank), not for links already made nor for new ones
//! to the running listener.

use std::io::Write;
use std::net::IpAddr;
use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::Context;

/// The CA certificate of the run.
pub const CA_CERT: &str = "ca.pem";
/// The CA's private key: on the learner's host only.
pub const CA_KEY: &str = "ca.key";
/// The CA's common name, which every certificate it issues names as its issuer.
pub const CA_NAME: &str = "ca.name";
/// This host's certificate.
pub const HOST_CERT: &str = "host.pem";
/// This host's private key.
pub const HOST_KEY: &str = "host.key";

/// How long the certificates made for a run are valid by default: a run may last days.
pub const DEFAULT_VALIDITY: Duration = Duration::from_secs(365 * 24 * 3600);

/// The flags that secure a link between hosts (`skein train --listen`, `skein worker
/// --remote`, `skein bridge`, a learner group's ranks).
#[derive(Debug, Clone, Default, PartialEq, Eq, clap::Args)]
pub struct LinkArgs {
    /// This host's credentials for a tls/ endpoint: ca.pem, host.pem and host.key (made
    /// by `skein credentials`; `skein train --listen tls/...` makes the run's own in
    /// RUN_DIR/tls when this is not given).
    #[arg(long, value_name = "DIR")]
    pub tls_dir: Option<PathBuf>,
    /// Allow plain TCP (a tcp/ endpoint) on an address other hosts can reach: no
    /// authentication and no encryption. Only for a network nobody else is on.
    #[arg(long)]
    pub insecure: bool,
}

impl LinkArgs {
    /// How the link of `endpoint`, given by `flag`, is secured ([`security_of`]), with
    /// the credentials checked ([`check_dir`]) before anything starts.
    pub fn security(&self, flag: &str, endpoint: &str) -> anyhow::Result<LinkSecurity> {
        let s = security_of(flag, endpoint, self.tls_dir.as_deref(), self.insecure)?;
        if let LinkSecurity::Tls(dir) = &s {
            check_dir(dir).with_context(|| format!("--tls-dir {}", dir.display()))?;
        }
        Ok(s)
    }

    /// The same flags for a child process (`skein bridge`, a rank).
    pub fn to_args(&self) -> Vec<String> {
        let mut a = Vec::new();
        if let Some(d) = &self.tls_dir {
            a.extend(["--tls-dir".to_string(), d.to_string_lossy().into_owned()]);
        }
        if self.insecure {
            a.push("--insecure".to_string());
        }
        a
    }
}

/// How a link between hosts is secured.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum LinkSecurity {
    /// Mutual TLS with the credentials in this directory.
    Tls(PathBuf),
    /// Plain TCP: on loopback, or where the user said `--insecure`.
    Plain,
}

/// The protocol and address of an endpoint `tls/HOST:PORT` or `tcp/HOST:PORT`.
pub fn split_endpoint(endpoint: &str) -> Option<(&str, &str)> {
    let (proto, rest) = endpoint.split_once('/')?;
    let (host, _port) = rest.rsplit_once(':')?;
    Some((proto, host.trim_start_matches('[').trim_end_matches(']')))
}

/// Whether `host` (a name or an address) can only be reached from this machine.
pub fn is_loopback(host: &str) -> bool {
    host == "localhost" || host.parse::<IpAddr>().is_ok_and(|ip| ip.is_loopback())
}

/// Decides how the link of `endpoint` (named by `flag` in messages) is secured:
/// `tls/...` needs a credentials directory; `tcp/...` is allowed on loopback, or
/// elsewhere with `insecure` (a warning, once); anything else is a usage error naming
/// the flag that fixes it.
pub fn security_of(flag: &str, endpoint: &str, tls_dir: Option<&Path>, insecure: bool) -> anyhow::Result<LinkSecurity> {
    super::check_endpoint(endpoint).with_context(|| flag.to_string())?;
    let Some((proto, host)) = split_endpoint(endpoint) else {
        crate::usage_bail!("{flag} {endpoint:?}: expected tls/HOST:PORT (or tcp/HOST:PORT)");
    };
    match proto {
        "tls" => {
            crate::usage_ensure!(
                !insecure,
                "{flag} {endpoint}: --insecure asks for plain TCP, and the endpoint asks for TLS; drop one"
            );
            let Some(dir) = tls_dir else {
                crate::usage_bail!(
                    "{flag} {endpoint}: a TLS link needs this host's credentials; give --tls-dir DIR (made by \
                     `skein credentials` from the run's CA)"
                );
            };
            Ok(LinkSecurity::Tls(dir.to_path_buf()))
        }
        "tcp" if is_loopback(host) || insecure => {
            if !is_loopback(host) {
                warn_insecure(flag, endpoint);
            }
            crate::usage_ensure!(
                tls_dir.is_none(),
                "{flag} {endpoint}: --tls-dir is for tls/ endpoints; write tls/{} to use it",
                endpoint.trim_start_matches("tcp/")
            );
            Ok(LinkSecurity::Plain)
        }
        "tcp" => crate::usage_bail!(
            "{flag} {endpoint}: plain TCP on a non-loopback address lets any host that reaches it read the policy \
             and send rollouts; use tls/{} (mutual TLS with the run's credentials), or pass --insecure on a \
             network nobody else can reach",
            endpoint.trim_start_matches("tcp/")
        ),
        _ => crate::usage_bail!("{flag} {endpoint:?}: expected tls/HOST:PORT (or tcp/HOST:PORT)"),
    }
}

/// The `--insecure` warning, printed once per process.
fn warn_insecure(flag: &str, endpoint: &str) {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        tracing::warn!(
            "{flag} {endpoint} with --insecure: the link is plain TCP, unauthenticated and unencrypted; any host that \
             reaches it can read the policy and send rollouts"
        );
    });
}

/// `skein credentials` options.
#[derive(Debug, Clone, clap::Args)]
pub struct CredentialsArgs {
    /// The run directory whose credentials (RUN_DIR/tls) issue the certificate.
    #[arg(long, value_name = "RUN_DIR", conflicts_with = "tls_dir", required_unless_present = "tls_dir")]
    pub run_dir: Option<PathBuf>,
    /// The run's credentials directory, where `skein train --listen tls/...` was given
    /// --tls-dir (it holds the CA's key).
    #[arg(long, value_name = "DIR")]
    pub tls_dir: Option<PathBuf>,
    /// Where to write the worker host's credentials (a new directory, mode 0700).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// The host's name in its certificate (repeat for more names or addresses).
    #[arg(long, default_value = "skein-worker-host")]
    pub name: Vec<String>,
    /// How long the certificate is valid (e.g. 30d, 12h, 90s). A link closes when its
    /// peer's certificate expires, and a host with an expired one cannot join.
    #[arg(long, default_value = "365d", value_parser = humantime::parse_duration)]
    pub valid_for: Duration,
}

/// `skein credentials`: issues a worker host's credentials into `--out`.
pub fn credentials(args: &CredentialsArgs) -> anyhow::Result<()> {
    let ca_dir = match (&args.tls_dir, &args.run_dir) {
        (Some(d), _) => d.clone(),
        (None, Some(r)) => r.join("tls"),
        (None, None) => crate::usage_bail!("give --run-dir RUN_DIR or --tls-dir DIR: the run whose CA issues it"),
    };
    crate::usage_ensure!(
        args.valid_for >= Duration::from_secs(1),
        "--valid-for {}: a certificate needs at least 1s",
        humantime::format_duration(args.valid_for)
    );
    crate::usage_ensure!(
        !args.out.join(HOST_KEY).exists(),
        "--out {}: it already holds a host's credentials; give a new directory (or delete that one)",
        args.out.display()
    );
    issue(&ca_dir, &args.out, &args.name, args.valid_for)?;
    println!(
        "{}: {CA_CERT}, {HOST_CERT} and {HOST_KEY} (mode 0600) for {}, valid for {}; copy it to the worker host and \
         run `skein worker --run RUN_ID --remote tls/LEARNER_HOST:PORT --tls-dir DIR` there",
        args.out.display(),
        args.name.join(", "),
        humantime::format_duration(args.valid_for)
    );
    Ok(())
}

/// Writes `text` to `path` with mode `mode`, replacing it.
fn write_file(path: &Path, text: &str, mode: u32) -> anyhow::Result<()> {
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(mode)
        .open(path)
        .with_context(|| format!("cannot write {}", path.display()))?;
    // An existing file keeps its mode through open(): set it.
    f.set_permissions(std::fs::Permissions::from_mode(mode))
        .with_context(|| format!("cannot set the mode of {}", path.display()))?;
    f.write_all(text.as_bytes()).and_then(|_| f.sync_all()).with_context(|| format!("cannot write {}", path.display()))
}

/// Reads the private key at `path`, refusing one that its group or others can read.
pub fn read_key(path: &Path) -> anyhow::Result<String> {
    let meta = std::fs::metadata(path).with_context(|| format!("cannot read the private key {}", path.display()))?;
    let mode = meta.permissions().mode() & 0o777;
    anyhow::ensure!(
        mode & 0o077 == 0,
        "the private key {} can be read by others (mode {mode:04o}); it must be private to its owner: chmod 600 {}",
        path.display(),
        path.display()
    );
    std::fs::read_to_string(path).with_context(|| format!("cannot read the private key {}", path.display()))
}

/// Checks a credentials directory for a link: its CA certificate, this host's
/// certificate, and a private key that only its owner can read.
pub fn check_dir(dir: &Path) -> anyhow::Result<()> {
    for f in [CA_CERT, HOST_CERT] {
        let p = dir.join(f);
        anyhow::ensure!(
            p.is_file(),
            "{} is missing: a credentials directory holds {CA_CERT}, {HOST_CERT} and {HOST_KEY} (made by `skein \
             credentials`, or by `skein train --listen tls/...`)",
            p.display()
        );
    }
    read_key(&dir.join(HOST_KEY)).map(|_| ())
}

/// A certificate's validity from now: `valid_for` from a minute ago (clocks differ).
fn validity(p: &mut rcgen::CertificateParams, valid_for: Duration) {
    let now = time::OffsetDateTime::now_utc();
    p.not_before = now - time::Duration::minutes(1);
    p.not_after = now + time::Duration::try_from(valid_for).unwrap_or(time::Duration::days(365 * 100));
}

/// The CA's parameters: what its certificate says, and what each issued certificate
/// names as its issuer.
fn ca_params(name: &str, valid_for: Duration) -> rcgen::CertificateParams {
    let mut p = rcgen::CertificateParams::default();
    p.distinguished_name = rcgen::DistinguishedName::new();
    p.distinguished_name.push(rcgen::DnType::CommonName, name);
    p.is_ca = rcgen::IsCa::Ca(rcgen::BasicConstraints::Unconstrained);
    p.key_usages = vec![rcgen::KeyUsagePurpose::KeyCertSign, rcgen::KeyUsagePurpose::DigitalSignature];
    validity(&mut p, valid_for);
    p
}

/// Makes a run's credentials in `dir` (created, mode 0700): a new CA named for `run`,
/// and this host's certificate for `names` (the names and addresses workers connect to).
/// Fails if `dir` already holds a CA: a run's CA is made once.
pub fn make_run_credentials(dir: &Path, run: &str, names: &[String]) -> anyhow::Result<()> {
    anyhow::ensure!(
        !dir.join(CA_CERT).exists(),
        "{} already holds a CA ({CA_CERT}); use it, or give another --tls-dir",
        dir.display()
    );
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    std::fs::set_permissions(dir, std::fs::Permissions::from_mode(0o700))
        .with_context(|| format!("cannot set the mode of {}", dir.display()))?;
    let name = format!("skein run {run} CA");
    let key = rcgen::KeyPair::generate().context("cannot make the CA's key")?;
    let cert = ca_params(&name, DEFAULT_VALIDITY * 10).self_signed(&key).context("cannot make the CA's certificate")?;
    write_file(&dir.join(CA_KEY), &key.serialize_pem(), 0o600)?;
    write_file(&dir.join(CA_NAME), &name, 0o644)?;
    write_file(&dir.join(CA_CERT), &cert.pem(), 0o644)?;
    issue(dir, dir, names, DEFAULT_VALIDITY)
}

/// Issues a host certificate for `names`, valid for `valid_for`, with the CA in `ca_dir`,
/// into `out` (created, mode 0700): `ca.pem`, `host.pem` and `host.key` (0600).
pub fn issue(ca_dir: &Path, out: &Path, names: &[String], valid_for: Duration) -> anyhow::Result<()> {
    let ca_key_path = ca_dir.join(CA_KEY);
    anyhow::ensure!(
        ca_key_path.is_file(),
        "{} has no CA key ({CA_KEY}): host certificates are issued on the learner's host, from the run's \
         credentials (RUN_DIR/tls, or the --tls-dir that `skein train --listen tls/...` was given)",
        ca_dir.display()
    );
    let ca_key = rcgen::KeyPair::from_pem(&read_key(&ca_key_path)?)
        .with_context(|| format!("{} is not a private key in PEM", ca_key_path.display()))?;
    let name = std::fs::read_to_string(ca_dir.join(CA_NAME))
        .with_context(|| format!("cannot read {}", ca_dir.join(CA_NAME).display()))?;
    let ca_pem = std::fs::read_to_string(ca_dir.join(CA_CERT))
        .with_context(|| format!("cannot read {}", ca_dir.join(CA_CERT).display()))?;
    let issuer = rcgen::Issuer::new(ca_params(name.trim(), DEFAULT_VALIDITY), ca_key);
    let mut p = rcgen::CertificateParams::new(names.to_vec())
        .with_context(|| format!("a certificate name is neither a DNS name nor an address: {names:?}"))?;
    p.distinguished_name = rcgen::DistinguishedName::new();
    p.distinguished_name.push(rcgen::DnType::CommonName, names.first().map_or("skein host", String::as_str));
    p.extended_key_usages =
        vec![rcgen::ExtendedKeyUsagePurpose::ServerAuth, rcgen::ExtendedKeyUsagePurpose::ClientAuth];
    p.key_usages = vec![rcgen::KeyUsagePurpose::DigitalSignature];
    validity(&mut p, valid_for);
    let key = rcgen::KeyPair::generate().context("cannot make the host's key")?;
    let cert = p.signed_by(&key, &issuer).context("cannot sign the host's certificate")?;
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    std::fs::set_permissions(out, std::fs::Permissions::from_mode(0o700))
        .with_context(|| format!("cannot set the mode of {}", out.display()))?;
    write_file(&out.join(HOST_KEY), &key.serialize_pem(), 0o600)?;
    write_file(&out.join(HOST_CERT), &cert.pem(), 0o644)?;
    if out != ca_dir {
        write_file(&out.join(CA_CERT), &ca_pem, 0o644)?;
    }
    Ok(())
}

/// The names a learner host's certificate is made for when it listens on `host`: that
/// address (unless it is every address), this machine's hostname, loopback, and `extra`
/// (`--tls-name`).
pub fn learner_names(host: &str, extra: &[String]) -> Vec<String> {
    let mut names: Vec<String> = Vec::new();
    let unspecified = host.parse::<IpAddr>().is_ok_and(|ip| ip.is_unspecified());
    if !unspecified && !host.is_empty() {
        names.push(host.to_string());
    }
    names.extend(extra.iter().cloned());
    if let Ok(h) = std::fs::read_to_string("/proc/sys/kernel/hostname") {
        names.push(h.trim().to_string());
    }
    names.extend(["localhost".to_string(), "127.0.0.1".to_string()]);
    let mut seen = std::collections::BTreeSet::new();
    names.retain(|n| !n.is_empty() && seen.insert(n.clone()));
    names
}

/// Sets zenoh's TLS transport in `c` to mutual TLS with the credentials in `dir`: every
/// peer must show a certificate of the run's CA, links are TLS only, and a link closes
/// when the peer's certificate expires.
pub fn configure(c: &mut zenoh::Config, dir: &Path) -> anyhow::Result<()> {
    check_dir(dir)?;
    let dir = dir.canonicalize().with_context(|| format!("cannot resolve {}", dir.display()))?;
    let path = |f: &str| serde_json::to_string(&dir.join(f).to_string_lossy()).expect("a string serialises");
    let set = |c: &mut zenoh::Config, k: &str, v: String| {
        c.insert_json5(k, &v).map_err(|e| anyhow::anyhow!("zenoh config {k} = {v}: {e}"))
    };
    set(c, "transport/link/protocols", "[\"tls\"]".into())?;
    set(c, "transport/link/tls/root_ca_certificate", path(CA_CERT))?;
    set(c, "transport/link/tls/listen_certificate", path(HOST_CERT))?;
    set(c, "transport/link/tls/listen_private_key", path(HOST_KEY))?;
    set(c, "transport/link/tls/connect_certificate", path(HOST_CERT))?;
    set(c, "transport/link/tls/connect_private_key", path(HOST_KEY))?;
    set(c, "transport/link/tls/enable_mtls", "true".into())?;
    set(c, "transport/link/tls/verify_name_on_connect", "true".into())?;
    set(c, "transport/link/tls/close_link_on_expiration", "true".into())?;
    Ok(())
}

/// Applies `security` to the zenoh config `c`.
pub fn apply(c: &mut zenoh::Config, security: &LinkSecurity) -> anyhow::Result<()> {
    match security {
        LinkSecurity::Tls(dir) => configure(c, dir),
        LinkSecurity::Plain => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn usage(r: anyhow::Result<LinkSecurity>) -> String {
        let e = r.unwrap_err();
        assert!(e.downcast_ref::<crate::usage::UsageError>().is_some(), "not a usage error: {e:#}");
        format!("{e:#}")
    }

    #[test]
    fn plain_tcp_off_loopback_needs_insecure_and_tls_needs_credentials() {
        assert_eq!(security_of("--listen", "tcp/127.0.0.1:7447", None, false).unwrap(), LinkSecurity::Plain);
        assert_eq!(security_of("--listen", "tcp/localhost:7447", None, false).unwrap(), LinkSecurity::Plain);
        assert_eq!(security_of("--listen", "tcp/0.0.0.0:7447", None, true).unwrap(), LinkSecurity::Plain);
        let e = usage(security_of("--listen", "tcp/0.0.0.0:7447", None, false));
        assert!(e.contains("tls/0.0.0.0:7447") && e.contains("--insecure"), "{e}");
        let e = usage(security_of("--remote", "tls/10.0.0.1:7447", None, false));
        assert!(e.contains("--tls-dir"), "{e}");
        let dir = Path::new("/nonexistent");
        assert_eq!(
            security_of("--remote", "tls/10.0.0.1:7447", Some(dir), false).unwrap(),
            LinkSecurity::Tls(dir.to_path_buf())
        );
        assert!(usage(security_of("--remote", "udp/10.0.0.1:7447", None, false)).contains("expected tls/"));
        assert!(usage(security_of("--remote", "tcp/host:99999", None, false)).contains("port from 0 to 65535"));
        assert!(usage(security_of("--remote", "tls/10.0.0.1:7447", Some(dir), true)).contains("drop one"));
    }

    #[test]
    fn credentials_are_made_private_and_a_readable_key_is_refused() {
        let root = std::env::temp_dir().join(format!("skein-tls-unit-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let run = root.join("run-tls");
        make_run_credentials(&run, "r1", &["10.0.0.1".into(), "learner".into()]).unwrap();
        for (f, mode) in [(CA_KEY, 0o600), (HOST_KEY, 0o600), (CA_CERT, 0o644), (HOST_CERT, 0o644)] {
            let m = std::fs::metadata(run.join(f)).unwrap().permissions().mode() & 0o777;
            assert_eq!(m, mode, "{f}");
        }
        assert!(make_run_credentials(&run, "r1", &[]).is_err(), "a second CA over the first");
        let worker = root.join("worker");
        issue(&run, &worker, &["worker-host".into()], Duration::from_secs(3600)).unwrap();
        check_dir(&worker).unwrap();
        assert!(!worker.join(CA_KEY).exists(), "the CA's key left the learner's host");
        assert_eq!(std::fs::read(worker.join(CA_CERT)).unwrap(), std::fs::read(run.join(CA_CERT)).unwrap());
        // No CA key, no issuing; a key others can read is refused, naming the fix.
        assert!(format!("{:#}", issue(&worker, &root.join("x"), &[], DEFAULT_VALIDITY).unwrap_err()).contains(CA_KEY));
        std::fs::set_permissions(worker.join(HOST_KEY), std::fs::Permissions::from_mode(0o644)).unwrap();
        let e = format!("{:#}", check_dir(&worker).unwrap_err());
        assert!(e.contains("chmod 600") && e.contains("0644"), "{e}");
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn a_learner_listening_everywhere_is_named_by_its_hostname_and_loopback() {
        let n = learner_names("0.0.0.0", &["gpu-box".into()]);
        assert!(!n.contains(&"0.0.0.0".to_string()) && n.contains(&"gpu-box".to_string()), "{n:?}");
        assert!(n.contains(&"127.0.0.1".to_string()) && n.contains(&"localhost".to_string()), "{n:?}");
        assert_eq!(learner_names("10.1.2.3", &[])[0], "10.1.2.3");
    }
}
