//! Many robots, one view: the stack on the network through Zenoh.
//!
//! On one robot iceoryx2 carries the samples; between robots and operators Zenoh does. This
//! crate holds both ends of that relay:
//!
//! - [`bridge`] (`wmr-bridge`, one per robot): a non-real-time process that taps the instance's
//!   topics as one more subscriber with safe overflow ([`wmr_runtime::tap`]) and publishes them
//!   under `wmr/<robot>/...` ([`keys`]), declares the liveliness token `wmr/<robot>/alive` while
//!   the stack runs, answers `status` and `summary`, and hands the requests of authenticated
//!   peers to the stack's own request path (`wmr_runtime::requests`, `wmr_runtime::parameters`),
//!   so every check the stack makes still applies.
//! - [`fleet`] (`wmr-fleet`): status of every robot, live lines of one, and the operator's
//!   requests (`rearm`, `set`, `fault`); [`simulate`] publishes what many bridges would, for the
//!   scale benchmark.
//!
//! Who may read and send what ([`docs/fleet.md`](../../../docs/fleet.md)): by default a bridge's
//! reading session takes only peers that log in (Zenoh's user-password authentication), and
//! its access control lets them read and nothing else, so that no peer can declare a robot's
//! keys through it; an open, unauthenticated mode exists only as an explicit option, and
//! `wmr-fleet` marks every row it reads that way. Requests are taken only on a second session
//! whose access control lets user `U` ask only under `request/U/`, so the key says who asked;
//! the bridge takes them from its `requests.operators` only. Every refusal it sees, and every
//! request it takes, is an event naming the user's line in the users file.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

pub mod bridge;
pub mod fleet;
pub mod simulate;

/// The key expressions of the fleet: every robot's keys live under `wmr/<robot>/`.
pub mod keys {
    /// The root of every key.
    pub const ROOT: &str = "wmr";
    /// Liveliness token, declared while the robot's stack runs and its bridge is up.
    pub const ALIVE: &str = "alive";
    /// Controller telemetry, decimated to the bridge's rate (protobuf
    /// `wmr_rt.ControllerTelemetry`, as `/telemetry` in `run.mcap`).
    pub const TELEMETRY: &str = "telemetry";
    /// Every event of the stack (JSON `EventRecord`, as a line of `events.jsonl`).
    pub const EVENTS: &str = "events";
    /// Every histogram interval (JSON `HistogramInterval`, as `/histograms` in `run.mcap`).
    pub const HISTOGRAMS: &str = "histograms";
    /// The robot's safe state (JSON [`crate::SafeState`]), on every change and once a second.
    pub const SAFE_STATE: &str = "safe_state";
    /// Queryable: the stack's status (JSON, what `wmr-stack status --json` prints).
    pub const STATUS: &str = "status";
    /// Queryable: the bridge's summary (JSON [`crate::RobotSummary`]).
    pub const SUMMARY: &str = "summary";
    /// Queryables of the requests: `request/<user>/rearm`, `request/<user>/set`,
    /// `request/<user>/fault` (the requests session's access control lets each user ask only
    /// under its own name).
    pub const REQUEST: &str = "request";

    /// `wmr/<robot>/<topic>`.
    pub fn of(robot: &str, topic: &str) -> String {
        format!("{ROOT}/{robot}/{topic}")
    }

    /// `wmr/<robot>/request/<user>/<name>`.
    pub fn request(robot: &str, user: &str, name: &str) -> String {
        format!("{ROOT}/{robot}/{REQUEST}/{user}/{name}")
    }

    /// The user and request named by a request key `wmr/<robot>/request/<user>/<name>`.
    pub fn user_and_request(key: &str) -> Option<(&str, &str)> {
        let rest = key.strip_prefix(ROOT)?.strip_prefix('/')?;
        let (_robot, rest) = rest.split_once('/')?;
        let rest = rest.strip_prefix(REQUEST)?.strip_prefix('/')?;
        rest.split_once('/')
    }

    /// The robot named by a key `wmr/<robot>/...`: `None` for another key, and for a chunk that
    /// is no robot name ([`crate::check_robot_name`]: a reply on `wmr/*/status` once showed a
    /// robot named `*`).
    pub fn robot_of(key: &str) -> Option<&str> {
        let rest = key.strip_prefix(ROOT)?.strip_prefix('/')?;
        rest.split('/')
            .next()
            .filter(|robot| crate::check_robot_name("robot", robot).is_ok())
    }
}

/// A bad setting of the bridge or the fleet tool: names the field, the value and what is
/// allowed.
#[derive(Debug, thiserror::Error)]
pub enum FleetConfigError {
    /// A field out of its range or format.
    #[error("{field} = {value}: {allowed}")]
    Invalid {
        /// The field (`robot`, `rate_hz`, `network.listen`, ...).
        field: String,
        /// Its value.
        value: String,
        /// What is allowed.
        allowed: String,
    },
    /// The configuration file cannot be read.
    #[error("reading {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// The configuration file is not valid TOML for this schema.
    #[error("{path}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// The parser's message (it names the key).
        message: String,
    },
    /// Zenoh refused the configuration built from these settings.
    #[error("the Zenoh configuration: {0}")]
    Zenoh(String),
    /// A secret file (a users file, a password file) that others may read, another user owns,
    /// or that is a link: refused by name.
    #[error(transparent)]
    Secret(#[from] wmr_rundir::private_dir::PrivateFileError),
}

fn invalid(field: &str, value: impl std::fmt::Display, allowed: &str) -> FleetConfigError {
    FleetConfigError::Invalid {
        field: field.to_owned(),
        value: value.to_string(),
        allowed: allowed.to_owned(),
    }
}

/// Longest robot name, characters.
pub const MAX_ROBOT_NAME: usize = 64;

/// Checks a robot name: one chunk of a key expression, 1 to [`MAX_ROBOT_NAME`] characters from
/// `A-Z a-z 0-9 - _ .` (no `/`, `*`, `$`, `?`, `#`: Zenoh gives them meaning).
pub fn check_robot_name(field: &str, name: &str) -> Result<(), FleetConfigError> {
    let ok = !name.is_empty()
        && name.len() <= MAX_ROBOT_NAME
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'));
    if ok {
        Ok(())
    } else {
        Err(invalid(
            field,
            format!("{name:?}"),
            "expected 1 to 64 characters from A-Z a-z 0-9 - _ .",
        ))
    }
}

/// Zenoh's role for a session.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ZenohMode {
    /// A peer: talks to other peers directly (one machine, or a LAN without a router).
    #[default]
    Peer,
    /// A client of a router (`zenohd`): a fleet with a router.
    Client,
}

impl ZenohMode {
    fn name(self) -> &'static str {
        match self {
            Self::Peer => "peer",
            Self::Client => "client",
        }
    }
}

/// Shortest and longest Zenoh lease, ms.
pub const LEASE_RANGE_MS: (u64, u64) = (200, 60_000);

/// Default lease, ms: a peer that stops answering (its process stopped, its link cut) is
/// dropped, with its liveliness tokens, within this time (Zenoh's own default is 10 s).
pub const DEFAULT_LEASE_MS: u64 = 1000;

/// How a session joins the Zenoh network.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct NetworkConfig {
    /// `peer` or `client`.
    pub mode: ZenohMode,
    /// Endpoints to listen on (`tcp/HOST:PORT`, `tls/HOST:PORT`; port 0: any free port).
    pub listen: Vec<String>,
    /// Endpoints to connect to (a router, or peers).
    pub connect: Vec<String>,
    /// Find peers by UDP multicast (a LAN without a router); off for tests and routed fleets.
    pub multicast_scouting: bool,
    /// Zenoh's lease, ms: how soon a silent peer and its tokens are dropped.
    pub lease_ms: u64,
    /// TLS for the `tls/` endpoints (absent: none may be used).
    pub tls: Option<TlsFiles>,
}

/// The TLS files of a session (`[network.tls]`; `--tls-ca`, `--tls-cert`, `--tls-key`): for a
/// link that leaves the machine. Both ends prove themselves with a certificate the fleet's
/// authority signed (mutual TLS); the connecting end checks that the other's certificate names
/// the host it connects to; the access control takes a certificate's common name as its
/// holder's name (an operator's user, a bridge's user), and the link is encrypted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TlsFiles {
    /// The fleet's certificate authority (PEM): every peer's certificate must be signed by it.
    pub ca: PathBuf,
    /// This end's certificate (PEM), signed by `ca`. Its common name is its holder's name in
    /// the access control (the user it logs in as); a listener's must also name, as a subject
    /// alternative name, the host or address its peers connect to.
    pub certificate: PathBuf,
    /// Its private key (PEM: PKCS#8, RSA or EC): mode 600, ours, no link.
    pub private_key: PathBuf,
}

impl TlsFiles {
    /// Checks the files before a session opens: the private key ours alone (mode 600, no
    /// link), the certificates readable PEM; the error names `field` and the file.
    pub fn check(&self, field: &str) -> Result<(), FleetConfigError> {
        wmr_rundir::private_dir::read_private_file(
            &format!("{field}.private_key"),
            &self.private_key,
        )?;
        for (name, path) in [("ca", &self.ca), ("certificate", &self.certificate)] {
            let text = std::fs::read_to_string(path).map_err(|e| {
                invalid(
                    &format!("{field}.{name}"),
                    path.display(),
                    &format!("unreadable: {e}"),
                )
            })?;
            if !text.contains("-----BEGIN CERTIFICATE-----") {
                return Err(invalid(
                    &format!("{field}.{name}"),
                    path.display(),
                    "expected a PEM certificate (-----BEGIN CERTIFICATE-----)",
                ));
            }
        }
        Ok(())
    }

    /// The Zenoh settings (`transport/link/tls`).
    fn zenoh_json(&self) -> serde_json::Value {
        let path = |p: &PathBuf| p.display().to_string();
        serde_json::json!({
            "root_ca_certificate": path(&self.ca),
            "listen_certificate": path(&self.certificate),
            "listen_private_key": path(&self.private_key),
            "connect_certificate": path(&self.certificate),
            "connect_private_key": path(&self.private_key),
            "enable_mtls": true,
            "verify_name_on_connect": true,
        })
    }
}

impl Default for NetworkConfig {
    fn default() -> Self {
        Self {
            mode: ZenohMode::Peer,
            listen: Vec::new(),
            connect: Vec::new(),
            multicast_scouting: true,
            lease_ms: DEFAULT_LEASE_MS,
            tls: None,
        }
    }
}

/// A user and the password it logs in with (Zenoh's user-password authentication).
#[derive(Debug, Clone, PartialEq)]
pub struct Credentials {
    /// The user.
    pub user: String,
    /// The password.
    pub password: String,
}

/// How a session authenticates itself or its peers, and what Zenoh's access control lets
/// through it.
#[derive(Debug, Clone, PartialEq)]
pub enum Authentication {
    /// No authentication, no access control: the open mode (`open = true`, `--open`), where
    /// anyone on the network reads, and may declare any robot's keys.
    None,
    /// A bridge's reading session (the default): a peer that connects must log in with a user
    /// of `users_file`; where the session connects (a router), it logs in with `login`. Zenoh's
    /// access control, default deny: every authenticated peer may subscribe, query and watch
    /// liveliness on `wmr/**`; this session itself puts, replies and declares only on
    /// `wmr/<robot>/**`; nothing a peer puts, replies or declares is taken.
    Reading {
        /// The `user:password` file of the peers that may connect (None: it only connects).
        users_file: Option<PathBuf>,
        /// How it logs in where it connects (None: it only listens).
        login: Option<Credentials>,
        /// The robot whose keys it publishes.
        robot: String,
    },
    /// A bridge's requests session: only peers with a user and password from
    /// `dictionary_file`; Zenoh's access control lets user `U` query
    /// `wmr/<robot>/request/U/**` only, so the key of a request names the user who sent it.
    Acceptor {
        /// The `user:password` file.
        dictionary_file: PathBuf,
        /// The users of the file ([`users_of`]).
        users: Vec<String>,
        /// The robot whose request keys the rules cover.
        robot: String,
    },
    /// A peer that logs in with `user` and `password` (the fleet tool, a simulated fleet).
    Initiator {
        /// The user.
        user: String,
        /// The password.
        password: String,
    },
}

impl Authentication {
    /// [`Authentication::Initiator`] with `credentials`, or [`Authentication::None`].
    pub fn login(credentials: Option<&Credentials>) -> Self {
        match credentials {
            Some(c) => Self::Initiator {
                user: c.user.clone(),
                password: c.password.clone(),
            },
            None => Self::None,
        }
    }
}

/// Reads a users file (`user:password` lines) and its users ([`users_of`]): a regular file of
/// this user that nobody else may read (no link), or it is refused by `field`.
pub fn read_users_file(field: &str, path: &Path) -> Result<Vec<(u32, String)>, FleetConfigError> {
    let text = wmr_rundir::private_dir::read_private_file(field, path)?;
    users_of(field, &text)
}

/// The users of a `user:password` file (Zenoh's format: one pair per line, blank lines
/// skipped, the user before the first `:`), in file order, each with its line number (from
/// 1). Every user must be usable as a key chunk ([`check_robot_name`]'s rule: the requests
/// session's access control puts it in a key), non-empty, with a password, and named once;
/// otherwise refused, naming `field`, the line and what is wrong (the password is never shown).
pub fn users_of(field: &str, text: &str) -> Result<Vec<(u32, String)>, FleetConfigError> {
    let mut users: Vec<(u32, String)> = Vec::new();
    for (index, line) in text.lines().enumerate() {
        let number = u32::try_from(index + 1).unwrap_or(u32::MAX);
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let at = format!("{field} line {number}");
        let Some((user, password)) = line.split_once(':') else {
            return Err(invalid(&at, "(no ':')", "expected user:password"));
        };
        let user = user.trim();
        if password.trim().is_empty() {
            return Err(invalid(
                &at,
                format!("user {user:?}"),
                "expected a password after the ':'",
            ));
        }
        check_robot_name(&at, user).map_err(|_| {
            invalid(
                &at,
                format!("user {user:?}"),
                "expected 1 to 64 characters from A-Z a-z 0-9 - _ . (a user names a key)",
            )
        })?;
        if let Some((first, _)) = users.iter().find(|(_, u)| u == user) {
            return Err(invalid(
                &at,
                format!("user {user:?}"),
                &format!("expected each user once (also on line {first})"),
            ));
        }
        users.push((number, user.to_owned()));
    }
    if users.is_empty() {
        return Err(invalid(field, "(no user)", "expected user:password lines"));
    }
    Ok(users)
}

impl NetworkConfig {
    /// Checks every field (`section` prefixes the field names in errors: `network`).
    pub fn validate(&self, section: &str) -> Result<(), FleetConfigError> {
        self.validate_as(|key| format!("{section}.{key}"))
    }

    /// [`NetworkConfig::validate`], each key named by `field` (`--connect` for a command-line
    /// option, say).
    pub fn validate_as(&self, field: impl Fn(&str) -> String) -> Result<(), FleetConfigError> {
        for (name, endpoints) in [("listen", &self.listen), ("connect", &self.connect)] {
            for endpoint in endpoints {
                check_endpoint(&field(name), endpoint)?;
                if endpoint.starts_with("tls/") && self.tls.is_none() {
                    return Err(invalid(
                        &field(name),
                        format!("{endpoint:?}"),
                        &format!(
                            "expected {} (ca, certificate, private_key) for a tls/ endpoint",
                            field("tls")
                        ),
                    ));
                }
            }
        }
        if !(LEASE_RANGE_MS.0..=LEASE_RANGE_MS.1).contains(&self.lease_ms) {
            return Err(invalid(
                &field("lease_ms"),
                self.lease_ms,
                "expected 200 to 60000 ms",
            ));
        }
        Ok(())
    }

    /// The Zenoh configuration of a session with these settings and `authentication`.
    pub fn zenoh_config(
        &self,
        authentication: &Authentication,
    ) -> Result<zenoh::Config, FleetConfigError> {
        let mut config = serde_json::json!({
            "mode": self.mode.name(),
            "listen": { "endpoints": self.listen },
            "connect": { "endpoints": self.connect },
            "scouting": {
                "multicast": { "enabled": self.multicast_scouting },
                "gossip": { "enabled": true },
            },
            "transport": { "link": { "tx": { "lease": self.lease_ms, "keep_alive": 4 } } },
        });
        if let Some(tls) = &self.tls {
            config["transport"]["link"]["tls"] = tls.zenoh_json();
        }
        match authentication {
            Authentication::None => {}
            Authentication::Reading {
                users_file,
                login,
                robot,
            } => {
                // Only the endpoints it was given: it connects to no peer it hears of.
                config["scouting"]["gossip"] = gossip_without_autoconnect();
                let mut usrpwd = serde_json::Map::new();
                if let Some(file) = users_file {
                    usrpwd.insert("dictionary_file".into(), file.display().to_string().into());
                }
                if let Some(login) = login {
                    usrpwd.insert("user".into(), login.user.clone().into());
                    usrpwd.insert("password".into(), login.password.clone().into());
                }
                config["transport"]["auth"] = serde_json::json!({ "usrpwd": usrpwd });
                config["access_control"] = serde_json::json!({
                    "enabled": true,
                    "default_permission": "deny",
                    "rules": [
                        read_rule(),
                        {
                            "id": "publish",
                            "messages": [
                                "put",
                                "delete",
                                "reply",
                                "declare_queryable",
                                "liveliness_token",
                            ],
                            "flows": ["egress"],
                            "permission": "allow",
                            "key_exprs": [keys::of(robot, "**")],
                        },
                    ],
                    "subjects": [{ "id": "everyone" }],
                    "policies": [{ "rules": ["read", "publish"], "subjects": ["everyone"] }],
                });
            }
            Authentication::Acceptor {
                dictionary_file,
                users,
                robot,
            } => {
                // The requests session never looks for peers nor connects to one it hears of:
                // it only takes the peers that connect to it.
                config["scouting"] = serde_json::json!({
                    "multicast": { "enabled": false },
                    "gossip": gossip_without_autoconnect(),
                });
                config["transport"]["auth"] = serde_json::json!({
                    "usrpwd": { "dictionary_file": dictionary_file.display().to_string() }
                });
                // User U may ask only under request/U/: the key names who asked.
                let mut rules = vec![serde_json::json!({
                    "id": "answer",
                    "messages": ["declare_queryable", "reply"],
                    "flows": ["egress"],
                    "permission": "allow",
                    "key_exprs": [keys::of(robot, &format!("{}/**", keys::REQUEST))],
                })];
                let mut subjects = vec![serde_json::json!({ "id": "everyone" })];
                let mut policies = vec![serde_json::json!({
                    "rules": ["answer"], "subjects": ["everyone"]
                })];
                for (index, user) in users.iter().enumerate() {
                    rules.push(serde_json::json!({
                        "id": format!("ask-{index}"),
                        "messages": ["query"],
                        "flows": ["ingress"],
                        "permission": "allow",
                        "key_exprs": [keys::request(robot, user, "**")],
                    }));
                    subjects.push(user_subject(
                        &format!("user-{index}"),
                        user,
                        self.tls.is_some(),
                    ));
                    policies.push(serde_json::json!({
                        "rules": [format!("ask-{index}")],
                        "subjects": [format!("user-{index}")],
                    }));
                }
                config["access_control"] = serde_json::json!({
                    "enabled": true,
                    "default_permission": "deny",
                    "rules": rules,
                    "subjects": subjects,
                    "policies": policies,
                });
            }
            Authentication::Initiator { user, password } => {
                // Only the endpoints it was given: it connects to no peer it hears of.
                config["scouting"]["gossip"] = gossip_without_autoconnect();
                config["transport"]["auth"] = serde_json::json!({
                    "usrpwd": { "user": user, "password": password }
                });
            }
        }
        zenoh::Config::from_json5(&config.to_string())
            .map_err(|e| FleetConfigError::Zenoh(e.to_string()))
    }
}

/// A fleet router's settings (`wmr-fleet router-config`): the configuration of a `zenohd` that
/// takes only peers that log in, and whose access control lets each robot's bridge user alone
/// publish, reply and declare on that robot's keys.
#[derive(Debug, Clone, PartialEq)]
pub struct RouterPlan {
    /// Endpoints the router listens on (`tcp/0.0.0.0:7447`).
    pub listen: Vec<String>,
    /// The `user:password` file of every peer: bridges, operators, readers (absolute, as
    /// zenohd reads it from wherever it runs).
    pub users_file: PathBuf,
    /// Each robot and the user its bridge logs in as.
    pub robots: Vec<(String, String)>,
    /// Lease, ms ([`DEFAULT_LEASE_MS`]).
    pub lease_ms: u64,
    /// TLS for its `tls/` endpoints; with it, a bridge's certificate must name its user too.
    pub tls: Option<TlsFiles>,
}

impl RouterPlan {
    /// Checks every field; the error names it.
    pub fn validate(&self) -> Result<(), FleetConfigError> {
        if self.listen.is_empty() {
            return Err(invalid(
                "--listen",
                "[]",
                "expected at least one tcp/HOST:PORT or tls/HOST:PORT",
            ));
        }
        for endpoint in &self.listen {
            check_endpoint("--listen", endpoint)?;
            if endpoint.starts_with("tls/") && self.tls.is_none() {
                return Err(invalid(
                    "--listen",
                    format!("{endpoint:?}"),
                    "expected --tls-ca, --tls-cert and --tls-key for a tls/ endpoint",
                ));
            }
        }
        if self.robots.is_empty() {
            return Err(invalid(
                "--robot",
                "[]",
                "expected at least one ROBOT=USER (the robot and its bridge's user)",
            ));
        }
        for (index, (robot, user)) in self.robots.iter().enumerate() {
            check_robot_name("--robot", robot)?;
            check_robot_name("--robot (its user)", user)?;
            if self.robots[..index].iter().any(|(r, _)| r == robot) {
                return Err(invalid("--robot", robot, "expected each robot once"));
            }
        }
        if !(LEASE_RANGE_MS.0..=LEASE_RANGE_MS.1).contains(&self.lease_ms) {
            return Err(invalid(
                "--lease-ms",
                self.lease_ms,
                "expected 200 to 60000 ms",
            ));
        }
        Ok(())
    }

    /// The router's configuration (JSON, which zenohd reads as JSON5).
    pub fn zenoh_json(&self) -> Result<serde_json::Value, FleetConfigError> {
        self.validate()?;
        let mut rules = vec![
            read_rule(),
            serde_json::json!({
                "id": "route",
                "messages": [
                    "put",
                    "delete",
                    "declare_subscriber",
                    "query",
                    "declare_queryable",
                    "reply",
                    "liveliness_token",
                    "declare_liveliness_subscriber",
                    "liveliness_query",
                ],
                "flows": ["egress"],
                "permission": "allow",
                "key_exprs": [format!("{}/**", keys::ROOT)],
            }),
        ];
        let mut subjects = vec![serde_json::json!({ "id": "everyone" })];
        let mut policies = vec![serde_json::json!({
            "rules": ["read", "route"], "subjects": ["everyone"]
        })];
        for (index, (robot, user)) in self.robots.iter().enumerate() {
            rules.push(serde_json::json!({
                "id": format!("publish-{index}"),
                "messages": ["put", "delete", "reply", "declare_queryable", "liveliness_token"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": [keys::of(robot, "**")],
            }));
            subjects.push(user_subject(
                &format!("bridge-{index}"),
                user,
                self.tls.is_some(),
            ));
            policies.push(serde_json::json!({
                "rules": [format!("publish-{index}")],
                "subjects": [format!("bridge-{index}")],
            }));
        }
        let mut link = serde_json::json!({ "tx": { "lease": self.lease_ms, "keep_alive": 4 } });
        if let Some(tls) = &self.tls {
            link["tls"] = tls.zenoh_json();
        }
        Ok(serde_json::json!({
            "mode": "router",
            "listen": { "endpoints": self.listen },
            "scouting": { "multicast": { "enabled": false }, "gossip": { "enabled": false } },
            "transport": {
                "link": link,
                "auth": { "usrpwd": { "dictionary_file": self.users_file.display().to_string() } },
            },
            "access_control": {
                "enabled": true,
                "default_permission": "deny",
                "rules": rules,
                "subjects": subjects,
                "policies": policies,
            },
        }))
    }
}

/// The access-control rule `read`: a peer may declare subscribers, query and watch liveliness
/// on `wmr/**` (what a reader does; nothing it could declare for a robot).
fn read_rule() -> serde_json::Value {
    serde_json::json!({
        "id": "read",
        "messages": [
            "declare_subscriber",
            "query",
            "declare_liveliness_subscriber",
            "liveliness_query",
        ],
        "flows": ["ingress"],
        "permission": "allow",
        "key_exprs": [format!("{}/**", keys::ROOT)],
    })
}

/// The access-control subject of `user`: its login, and with TLS its certificate's common name
/// too (both must name it: a TCP link, which has no certificate, matches no such subject).
fn user_subject(id: &str, user: &str, tls: bool) -> serde_json::Value {
    if tls {
        serde_json::json!({ "id": id, "usernames": [user], "cert_common_names": [user] })
    } else {
        serde_json::json!({ "id": id, "usernames": [user] })
    }
}

/// Zenoh's gossip kept (Zenoh warns without it: it de-duplicates routed data) but with no
/// autoconnection: an authenticated session never connects to a peer it only heard of (such a
/// peer could declare a robot's keys to a reader that trusts its session).
fn gossip_without_autoconnect() -> serde_json::Value {
    serde_json::json!({ "enabled": true, "autoconnect": [] })
}

/// Checks an endpoint: this build carries Zenoh's TCP and TLS transports only.
pub fn check_endpoint(field: &str, endpoint: &str) -> Result<(), FleetConfigError> {
    let address = endpoint
        .strip_prefix("tcp/")
        .or_else(|| endpoint.strip_prefix("tls/"))
        .unwrap_or_default();
    let port_ok = address
        .rsplit_once(':')
        .is_some_and(|(host, port)| !host.is_empty() && port.parse::<u16>().is_ok());
    if port_ok {
        Ok(())
    } else {
        Err(invalid(
            field,
            format!("{endpoint:?}"),
            "expected tcp/HOST:PORT or tls/HOST:PORT (this build carries Zenoh's TCP and TLS \
             transports only)",
        ))
    }
}

/// Reads a password file: its first line (the line's end is not part of the password). It must
/// be a regular file of this user that nobody else may read (no link), or it is refused by name.
pub fn read_password(path: &Path) -> Result<String, FleetConfigError> {
    read_password_as("--password-file", path)
}

/// [`read_password`], the file named `field` in errors (`reading.password_file`).
pub fn read_password_as(field: &str, path: &Path) -> Result<String, FleetConfigError> {
    let text = wmr_rundir::private_dir::read_private_file(field, path)?;
    let password = text.lines().next().unwrap_or_default().to_owned();
    if password.is_empty() {
        return Err(invalid(
            field,
            path.display(),
            "expected the password on the file's first line",
        ));
    }
    Ok(password)
}

/// The robot's safe state, as `wmr/<robot>/safe_state` carries it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SafeState {
    /// The plant: `running`, `holding` (the last command held, none fresh) or `safe_stop`.
    pub plant: String,
    /// The controller's newest output: `tracking` (the law's) or `safe_output`.
    pub controller: String,
    /// Plant time it refers to, s.
    pub plant_time_s: f64,
}

/// The bridge's summary of its robot (`wmr/<robot>/summary`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobotSummary {
    /// The robot's name on the network.
    pub robot: String,
    /// The stack instance it bridges.
    pub instance: String,
    /// Whether the stack runs (the liveliness token is declared).
    pub stack_up: bool,
    /// Telemetry rate, Hz.
    pub rate_hz: f64,
    /// Endpoints of the authenticated session that takes requests (empty: requests refused).
    pub requests_endpoints: Vec<String>,
    /// Samples the bridge published since it started, per key.
    pub published: std::collections::BTreeMap<String, u64>,
    /// Requests taken from authenticated peers.
    pub requests_taken: u64,
    /// Requests refused (on the reading session, or of a user who is not an operator).
    pub requests_refused: u64,
    /// Logins Zenoh refused (a wrong password or an unknown user), since the bridge started.
    #[serde(default)]
    pub logins_refused: u64,
    /// Writes on the fleet's keys (puts, replies, queryables, liveliness tokens) the reading
    /// session's access control denied a peer, since the bridge started (what a spoofer
    /// tries; each distinct one is a `NetworkWriteDenied` event).
    #[serde(default)]
    pub writes_denied: u64,
    /// Latency histograms of the stack since the bridge attached, by name.
    pub histograms: std::collections::BTreeMap<String, wmr_rundir::histogram::HistogramSummary>,
}

/// [`FleetRow::reading`] of a row read by a session that logged in.
pub const READ_AUTHENTICATED: &str = "authenticated";
/// [`FleetRow::reading`] of a row read in the open mode: anyone could have declared it.
pub const READ_OPEN: &str = "open";

/// One robot in `wmr-fleet status`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FleetRow {
    /// The robot.
    pub robot: String,
    /// How it was read: `authenticated` (through bridges or a router that took only
    /// logged-in peers) or `open` (unauthenticated: anyone could have declared it).
    pub reading: String,
    /// `up` (its liveliness token is present) or `down`.
    pub alive: String,
    /// The plant's state (`running`, `holding`, `safe_stop`), null when down.
    pub safe_state: Option<String>,
    /// The controller's (`tracking`, `safe_output`), null when down.
    pub controller: Option<String>,
    /// Plant time, s.
    pub plant_time_s: Option<f64>,
    /// Integral of `|e_v|` so far, `[m, rad]`.
    pub iae: Option<[f64; 2]>,
    /// Deadline misses so far, all loops and causes.
    pub misses: Option<u64>,
    /// Samples lost so far, all topics.
    pub lost: Option<u64>,
    /// The newest event's kind.
    pub last_event: Option<String>,
    /// How many answerers replied to this robot's `status` (its own bridge: 1; 0 when no
    /// bridge answered). More than one: two bridges name the robot, or (read in the open mode)
    /// someone declares its keys; the row shows a live report if any answer was one.
    #[serde(default)]
    pub status_answers: u32,
}

impl FleetRow {
    /// A robot known to be down (or that did not answer).
    pub fn down(robot: &str) -> Self {
        Self {
            robot: robot.to_owned(),
            reading: READ_AUTHENTICATED.into(),
            alive: "down".into(),
            safe_state: None,
            controller: None,
            plant_time_s: None,
            iae: None,
            misses: None,
            lost: None,
            last_event: None,
            status_answers: 0,
        }
    }

    /// The row of a robot from its status (the JSON of `wmr-stack status --json`).
    pub fn of(robot: &str, alive: bool, status: &wmr_rundir::records::StatusReport) -> Self {
        Self {
            robot: robot.to_owned(),
            reading: READ_AUTHENTICATED.into(),
            alive: if alive { "up" } else { "down" }.into(),
            safe_state: Some(status.plant.clone()),
            controller: Some(status.controller.clone()),
            plant_time_s: Some(status.plant_time_s),
            iae: Some(status.iae),
            misses: Some(
                status
                    .deadline_misses
                    .values()
                    .map(|m| m.own + m.outside + m.unattributed)
                    .sum(),
            ),
            lost: Some(status.lost.values().sum()),
            last_event: status.last_event.clone(),
            status_answers: 1,
        }
    }
}
