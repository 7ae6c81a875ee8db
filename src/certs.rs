//! `lidarfleet certs`: the fleet's certificate authority, and one identity per router, robot and
//! base-station service, for Zenoh's mutual TLS and the router's access control.
//!
//! ```text
//! OUT/ca/ca.pem, ca.key         the authority; ca.key stays with whoever adds robots
//! OUT/<name>/ca.pem             the authority's certificate, to check the other end
//! OUT/<name>/cert.pem, key.pem  the identity: common name <name>, signed by the authority
//! ```
//!
//! A folder `OUT/<name>` is what one host needs (`--tls-dir`). The robot's processes share the
//! robot's identity, whose common name is its robot id: that is the name the router's access
//! control confines to `fleet/<robot>/**`. An existing authority is reused, so adding a robot
//! later signs its identity with the same one; existing identities are kept unless `--force`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use clap::Args;
use lidarfleet_proto::RobotId;
use rcgen::{
    BasicConstraints, CertificateParams, DnType, ExtendedKeyUsagePurpose, IsCa, Issuer, KeyPair,
    KeyUsagePurpose,
};

#[derive(Debug, Args)]
pub struct CertsArgs {
    /// The folder to write into (see above).
    #[arg(long, default_value = "deploy/certs")]
    pub out: PathBuf,
    /// Robots to make identities for (robot ids).
    #[arg(long, value_delimiter = ',')]
    pub robots: Vec<RobotId>,
    /// Base-station services to make identities for; the router's `--acl-base` lists the same.
    #[arg(long, value_delimiter = ',', default_value = "base")]
    pub base: Vec<String>,
    /// Names (DNS names or IP addresses) by which clients reach the router; each client checks
    /// the router's certificate against the name in its endpoint. Empty: no router identity.
    #[arg(
        long = "router-names",
        value_delimiter = ',',
        default_value = "router,localhost,127.0.0.1"
    )]
    pub router_names: Vec<String>,
    /// How long the identities are valid.
    #[arg(long, default_value_t = 825)]
    pub days: u32,
    /// Replace identities that exist already.
    #[arg(long)]
    pub force: bool,
}

/// The authority's folder under `--out`, so no identity may be called this.
const AUTHORITY: &str = "ca";

/// One certificate to issue: its common name and the names it answers to.
struct Identity {
    name: String,
    alt_names: Vec<String>,
}

pub fn run(args: CertsArgs) -> anyhow::Result<()> {
    let mut identities = Vec::new();
    anyhow::ensure!(
        args.router_names.iter().all(|n| !n.is_empty()),
        "--router-names: an empty name"
    );
    if !args.router_names.is_empty() {
        identities.push(Identity {
            name: "router".into(),
            alt_names: args.router_names.clone(),
        });
    }
    for robot in &args.robots {
        identities.push(Identity {
            name: robot.to_string(),
            alt_names: vec![robot.to_string()],
        });
    }
    for service in &args.base {
        if service.is_empty()
            || !service
                .bytes()
                .all(|b| b.is_ascii_alphanumeric() || b == b'-')
        {
            bail!("--base: {service:?} is not a name (letters, digits and '-')");
        }
        if args.robots.iter().any(|r| r.as_str() == service) || service == "router" {
            bail!("--base: {service:?} is also a robot's or the router's name");
        }
        identities.push(Identity {
            name: service.clone(),
            alt_names: vec![service.clone()],
        });
    }
    if let Some(clash) = identities.iter().find(|i| i.name == AUTHORITY) {
        bail!(
            "{:?} names the authority's folder; choose another name",
            clash.name
        );
    }
    let (ca_pem, issuer) = authority(&args.out.join(AUTHORITY))?;
    for identity in &identities {
        let dir = args.out.join(&identity.name);
        if dir.join("cert.pem").exists() && !args.force {
            println!("{}: kept (exists; --force replaces it)", dir.display());
            continue;
        }
        let (cert, key) = issue(identity, &issuer, args.days)?;
        write(&dir.join("ca.pem"), &ca_pem)?;
        write(&dir.join("cert.pem"), &cert)?;
        write_private(&dir.join("key.pem"), &key)?;
        println!(
            "{}: {} ({})",
            dir.display(),
            identity.name,
            identity.alt_names.join(", ")
        );
    }
    Ok(())
}

/// The authority in `dir`, made there if it is not yet.
fn authority(dir: &Path) -> anyhow::Result<(String, Issuer<'static, KeyPair>)> {
    let (cert_path, key_path) = (dir.join("ca.pem"), dir.join("ca.key"));
    if cert_path.exists() {
        let cert = read(&cert_path)?;
        let key = KeyPair::from_pem(&read(&key_path)?)
            .with_context(|| format!("{}: not a private key", key_path.display()))?;
        let issuer = Issuer::from_ca_cert_pem(&cert, key)
            .with_context(|| format!("{}: not a CA certificate", cert_path.display()))?;
        println!("{}: reusing the authority", dir.display());
        return Ok((cert, issuer));
    }
    let mut params = CertificateParams::new(Vec::new())?;
    params
        .distinguished_name
        .push(DnType::CommonName, "lidarfleet fleet authority");
    params.is_ca = IsCa::Ca(BasicConstraints::Constrained(0));
    params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
    let (not_before, not_after) = validity(3650)?;
    params.not_before = not_before;
    params.not_after = not_after;
    let key = KeyPair::generate()?;
    let cert = params.self_signed(&key)?.pem();
    write(&cert_path, &cert)?;
    write_private(&key_path, &key.serialize_pem())?;
    println!("{}: new authority", dir.display());
    Ok((cert, Issuer::new(params, key)))
}

/// A certificate and private key for `identity`, signed by `issuer`.
fn issue(
    identity: &Identity,
    issuer: &Issuer<'static, KeyPair>,
    days: u32,
) -> anyhow::Result<(String, String)> {
    let mut params = CertificateParams::new(identity.alt_names.clone())
        .with_context(|| format!("{}: bad names {:?}", identity.name, identity.alt_names))?;
    params
        .distinguished_name
        .push(DnType::CommonName, identity.name.as_str());
    params.use_authority_key_identifier_extension = true;
    params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
    // A process may both accept and open links, so every identity may serve as either end.
    params.extended_key_usages = vec![
        ExtendedKeyUsagePurpose::ClientAuth,
        ExtendedKeyUsagePurpose::ServerAuth,
    ];
    let (not_before, not_after) = validity(days)?;
    params.not_before = not_before;
    params.not_after = not_after;
    let key = KeyPair::generate()?;
    let cert = params.signed_by(&key, issuer)?.pem();
    Ok((cert, key.serialize_pem()))
}

/// From a day ago (clocks on robots drift) to `days` from now.
fn validity(days: u32) -> anyhow::Result<(time::OffsetDateTime, time::OffsetDateTime)> {
    anyhow::ensure!(days > 0, "--days must be positive");
    let now = time::OffsetDateTime::now_utc();
    Ok((
        now - time::Duration::days(1),
        now + time::Duration::days(i64::from(days)),
    ))
}

fn read(path: &Path) -> anyhow::Result<String> {
    std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))
}

fn write(path: &Path, text: &str) -> anyhow::Result<()> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))
}

/// Writes a private key readable by its owner only.
fn write_private(path: &Path, text: &str) -> anyhow::Result<()> {
    use std::os::unix::fs::PermissionsExt;
    write(path, text)?;
    std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o600))
        .with_context(|| format!("restricting {}", path.display()))
}
