//! Opening the Zenoh session the bridge runs on, and the key names it uses.
//!
//! On the robot, `zenoh-bridge-dds` maps DDS topic `T` to Zenoh key `T` (or `S/T` with
//! `--scope S`), so the keys are literally `rt/lowstate`, `rt/arm_sdk`, … behind an optional
//! prefix. The session is a Zenoh peer by default, with multicast scouting off so it only talks
//! to the endpoints it is given (a lab network often has more than one robot); `client` mode
//! connects through a router. A Zenoh JSON5 config file, when given, is the base and the options
//! here are applied on top of it.

use std::path::PathBuf;

use zenoh::{Session, Wait};

use super::BridgeError;
use crate::robot::joints::Side;

/// Zenoh session role.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Mode {
    /// Talk to the endpoints directly (the default; what `zenoh-bridge-dds` accepts).
    #[default]
    Peer,
    /// Go through a Zenoh router.
    Client,
}

impl Mode {
    fn as_str(self) -> &'static str {
        match self {
            Mode::Peer => "peer",
            Mode::Client => "client",
        }
    }
}

/// How to open the session.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SessionOptions {
    /// Peer or client.
    pub mode: Mode,
    /// Endpoints to connect to, e.g. `tcp/192.168.123.161:7447`.
    pub connect: Vec<String>,
    /// Endpoints to listen on, e.g. `tcp/127.0.0.1:7447`.
    pub listen: Vec<String>,
    /// Multicast scouting (off unless asked for: discovery would find every robot on the LAN).
    pub multicast_scouting: bool,
    /// A Zenoh JSON5 config file to start from.
    pub config_file: Option<PathBuf>,
}

impl SessionOptions {
    /// A peer that connects to `endpoint`.
    pub fn connect_to(endpoint: impl Into<String>) -> Self {
        SessionOptions { connect: vec![endpoint.into()], ..SessionOptions::default() }
    }

    /// A peer that listens on `endpoint`.
    pub fn listen_on(endpoint: impl Into<String>) -> Self {
        SessionOptions { listen: vec![endpoint.into()], ..SessionOptions::default() }
    }

    /// One line for logs: `peer, connect tcp/…, listen tcp/…`.
    pub fn describe(&self) -> String {
        let mut s = self.mode.as_str().to_owned();
        if !self.connect.is_empty() {
            s += &format!(", connect {}", self.connect.join(" "));
        }
        if !self.listen.is_empty() {
            s += &format!(", listen {}", self.listen.join(" "));
        }
        if let Some(file) = &self.config_file {
            s += &format!(", config {}", file.display());
        }
        s
    }

    /// The Zenoh configuration these options describe.
    pub fn to_config(&self) -> Result<zenoh::Config, BridgeError> {
        let zerr = |what: String| move |source: zenoh::Error| BridgeError::Zenoh { what, source };
        let mut config = match &self.config_file {
            Some(path) => {
                zenoh::Config::from_file(path).map_err(zerr(format!("reading the config file {}", path.display())))?
            }
            None => zenoh::Config::default(),
        };
        let json = |v: &[String]| serde_json::to_string(v).unwrap_or_else(|_| "[]".to_owned());
        config.insert_json5("mode", &format!("\"{}\"", self.mode.as_str())).map_err(zerr("setting mode".into()))?;
        if !self.connect.is_empty() {
            config
                .insert_json5("connect/endpoints", &json(&self.connect))
                .map_err(zerr(format!("connect endpoints {:?}", self.connect)))?;
        }
        if !self.listen.is_empty() {
            config
                .insert_json5("listen/endpoints", &json(&self.listen))
                .map_err(zerr(format!("listen endpoints {:?}", self.listen)))?;
        }
        if self.config_file.is_none() || self.multicast_scouting {
            config
                .insert_json5("scouting/multicast/enabled", if self.multicast_scouting { "true" } else { "false" })
                .map_err(zerr("setting scouting/multicast/enabled".into()))?;
        }
        Ok(config)
    }

    /// Opens the session (blocking until Zenoh has started; connecting to an endpoint that is not
    /// up yet is retried by Zenoh in the background).
    pub fn open(&self) -> Result<Session, BridgeError> {
        let config = self.to_config()?;
        zenoh::open(config)
            .wait()
            .map_err(|source| BridgeError::Zenoh { what: format!("opening the session ({})", self.describe()), source })
    }
}

/// The keys of the G1 topics, behind an optional scope prefix.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    /// `rt/lowstate` (LowState_, robot → console).
    pub lowstate: String,
    /// `rt/arm_sdk` (LowCmd_, console → robot).
    pub arm_sdk: String,
    /// `rt/dex3/{left,right}/state` (HandState_).
    pub hand_state: [String; 2],
    /// `rt/dex3/{left,right}/cmd` (HandCmd_).
    pub hand_cmd: [String; 2],
    /// `rt/api/sport/request` (Request_).
    pub sport_request: String,
    /// `rt/api/sport/response` (Response_).
    pub sport_response: String,
    /// `rt/sportmodestate` (hg SportModeState_).
    pub sport_state: String,
    /// `rt/lowcmd`: never published by the console; named so tools can warn about it.
    pub lowcmd: String,
    /// `rt/camera/head`: the simulator's head camera (JPEG with the image server's header). A
    /// real G1's camera comes from its image server over ZeroMQ instead.
    pub camera: String,
}

impl Keys {
    /// The keys under `scope` (`None` or `""` for none). A scope is one or more key chunks without
    /// wildcards, e.g. `robot1` or `lab/g1-a`.
    pub fn new(scope: Option<&str>) -> Result<Keys, BridgeError> {
        let prefix = match scope.map(|s| s.trim_matches('/')) {
            None | Some("") => String::new(),
            Some(s) => {
                if s.contains(['*', '$', '#', '?']) || s.contains("//") || s.chars().any(char::is_whitespace) {
                    return Err(BridgeError::Config(format!(
                        "scope {s:?}: expected key chunks like \"robot1\" or \"lab/g1\" (no wildcards, spaces or empty chunks)"
                    )));
                }
                format!("{s}/")
            }
        };
        let k = |t: &str| format!("{prefix}{t}");
        let side = |f: &dyn Fn(Side) -> String| [f(Side::Left), f(Side::Right)];
        Ok(Keys {
            lowstate: k("rt/lowstate"),
            arm_sdk: k("rt/arm_sdk"),
            hand_state: side(&|s| k(&format!("rt/dex3/{}/state", s.name()))),
            hand_cmd: side(&|s| k(&format!("rt/dex3/{}/cmd", s.name()))),
            sport_request: k("rt/api/sport/request"),
            sport_response: k("rt/api/sport/response"),
            sport_state: k("rt/sportmodestate"),
            lowcmd: k("rt/lowcmd"),
            camera: k("rt/camera/head"),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_follow_the_bridge_mapping() {
        let k = Keys::new(None).unwrap();
        assert_eq!(k.lowstate, "rt/lowstate");
        assert_eq!(k.hand_cmd[1], "rt/dex3/right/cmd");
        let k = Keys::new(Some("/lab/g1/")).unwrap();
        assert_eq!(k.arm_sdk, "lab/g1/rt/arm_sdk");
        assert_eq!(k.sport_request, "lab/g1/rt/api/sport/request");
        for bad in ["a/*", "a//b", "x y", "$"] {
            let e = Keys::new(Some(bad)).unwrap_err().to_string();
            assert!(e.contains("scope"), "{e}");
        }
    }

    #[test]
    fn options_build_a_config() {
        let opts = SessionOptions {
            connect: vec!["tcp/127.0.0.1:7447".into()],
            listen: vec!["tcp/127.0.0.1:7448".into()],
            ..SessionOptions::default()
        };
        let c = opts.to_config().unwrap();
        assert_eq!(c.get_json("mode").unwrap(), "\"peer\"");
        assert!(c.get_json("connect/endpoints").unwrap().contains("tcp/127.0.0.1:7447"));
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
        let bad = SessionOptions::connect_to("nonsense");
        let e = bad.to_config().unwrap_err().to_string();
        assert!(e.contains("nonsense"), "{e}");
        assert!(opts.describe().contains("listen tcp/127.0.0.1:7448"));
    }
}
