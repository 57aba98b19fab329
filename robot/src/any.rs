//! Choosing a message type at run time: [`MessageType`] names the types the codec knows, and
//! [`AnyMessage`] holds one decoded value of any of them. The CLI (`stageact bridge …`), the
//! fuzz target and the property tests go through here; the control path uses the concrete types.

use std::fmt;
use std::str::FromStr;

use serde::Serialize;

use super::api::{Request, Response};
use super::cdr::{DecodeError, Message};
use super::hg::{
    HandCmd, HandState, ImuState, LowCmd, LowState, MotorCmd, MotorState, PressSensorState, SportModeState,
};

macro_rules! registry {
    ($($variant:ident($t:ty)),* $(,)?) => {
        /// A message type of the codec, named on the command line by its IDL name (`LowState_`).
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
        pub enum MessageType {
            $(
                #[doc = concat!("[`", stringify!($t), "`]")]
                $variant,
            )*
        }

        impl MessageType {
            /// Every type, in a stable order.
            pub const ALL: &'static [MessageType] = &[$(MessageType::$variant),*];

            /// The IDL name, e.g. `LowState_`.
            pub fn name(self) -> &'static str {
                match self {
                    $(MessageType::$variant => <$t as Message>::NAME,)*
                }
            }

            /// The DDS type name, e.g. `unitree_hg::msg::dds_::LowState_`.
            pub fn type_name(self) -> &'static str {
                match self {
                    $(MessageType::$variant => <$t as Message>::TYPE_NAME,)*
                }
            }
        }

        /// One decoded message of any [`MessageType`]. It serialises (serde) as the message
        /// itself, with the IDL's field names.
        #[derive(Debug, Clone, PartialEq, Serialize)]
        #[serde(untagged)]
        pub enum AnyMessage {
            $(
                #[doc = concat!("A [`", stringify!($t), "`].")]
                $variant(Box<$t>),
            )*
        }

        impl AnyMessage {
            /// Decodes `payload` as type `ty`; with `check`, also checks the CRC of the types
            /// that carry one ([`Message::decode_checked`]).
            pub fn decode(ty: MessageType, payload: &[u8], check: bool) -> Result<Self, DecodeError> {
                Ok(match ty {
                    $(MessageType::$variant => AnyMessage::$variant(Box::new(if check {
                        <$t>::decode_checked(payload)?
                    } else {
                        <$t>::decode(payload)?
                    })),)*
                })
            }

            /// Parses the JSON that serialising an `AnyMessage` of type `ty` gives.
            pub fn from_json(ty: MessageType, json: &str) -> Result<Self, serde_json::Error> {
                Ok(match ty {
                    $(MessageType::$variant => AnyMessage::$variant(Box::new(serde_json::from_str(json)?)),)*
                })
            }

            /// The message's type.
            pub fn message_type(&self) -> MessageType {
                match self {
                    $(AnyMessage::$variant(_) => MessageType::$variant,)*
                }
            }

            /// Appends the payload: with `fill_crc`, [`Message::encode_with_crc`], otherwise
            /// [`Message::encode`] (the `crc` field as it is).
            pub fn encode(&self, out: &mut Vec<u8>, fill_crc: bool) {
                match self {
                    $(AnyMessage::$variant(m) => if fill_crc { m.encode_with_crc(out) } else { m.encode(out) },)*
                }
            }
        }
    };
}

registry! {
    LowState(LowState),
    LowCmd(LowCmd),
    MotorState(MotorState),
    MotorCmd(MotorCmd),
    ImuState(ImuState),
    HandState(HandState),
    HandCmd(HandCmd),
    PressSensorState(PressSensorState),
    SportModeState(SportModeState),
    Request(Request),
    Response(Response),
}

impl fmt::Display for MessageType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// A type name that is none of [`MessageType::ALL`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown message type `{0}`: expected one of {names}", names = type_list())]
pub struct UnknownType(pub String);

fn type_list() -> String {
    MessageType::ALL.iter().map(|t| t.name()).collect::<Vec<_>>().join(", ")
}

impl FromStr for MessageType {
    type Err = UnknownType;

    /// Accepts the IDL name (`LowState_`), without the underscore (`LowState`), or the DDS type
    /// name (`unitree_hg::msg::dds_::LowState_`, or `unitree_hg/msg/LowState` as ROS 2 writes it), in
    /// any case.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bare = s.trim().trim_end_matches('_');
        let bare = bare.rsplit([':', '/']).next().unwrap_or(bare);
        MessageType::ALL
            .iter()
            .copied()
            .find(|t| t.name().trim_end_matches('_').eq_ignore_ascii_case(bare))
            .ok_or_else(|| UnknownType(s.to_owned()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn type_names_parse_in_every_spelling() {
        for t in MessageType::ALL {
            assert_eq!(t.name().parse::<MessageType>().unwrap(), *t);
            assert_eq!(t.type_name().parse::<MessageType>().unwrap(), *t);
            assert_eq!(t.name().trim_end_matches('_').to_lowercase().parse::<MessageType>().unwrap(), *t);
        }
        assert_eq!("IMUState_".parse::<MessageType>().unwrap(), MessageType::ImuState);
        let err = "LowStat".parse::<MessageType>().unwrap_err().to_string();
        assert!(err.starts_with("unknown message type `LowStat`: expected one of LowState_, LowCmd_, "), "{err}");
    }

    #[test]
    fn every_type_round_trips_its_default_through_json_and_cdr() {
        for &t in MessageType::ALL {
            let empty = AnyMessage::decode(t, &[], false).unwrap_err();
            assert!(empty.to_string().starts_with(t.name()), "{empty}");
            let default = default_of(t);
            let mut bytes = Vec::new();
            default.encode(&mut bytes, true);
            let back = AnyMessage::decode(t, &bytes, true).unwrap();
            assert_eq!(back.message_type(), t);
            let json = serde_json::to_string(&back).unwrap();
            assert_eq!(AnyMessage::from_json(t, &json).unwrap(), back);
        }
    }

    fn default_of(t: MessageType) -> AnyMessage {
        match t {
            MessageType::LowState => AnyMessage::LowState(Box::default()),
            MessageType::LowCmd => AnyMessage::LowCmd(Box::default()),
            MessageType::MotorState => AnyMessage::MotorState(Box::default()),
            MessageType::MotorCmd => AnyMessage::MotorCmd(Box::default()),
            MessageType::ImuState => AnyMessage::ImuState(Box::default()),
            MessageType::HandState => AnyMessage::HandState(Box::default()),
            MessageType::HandCmd => AnyMessage::HandCmd(Box::default()),
            MessageType::PressSensorState => AnyMessage::PressSensorState(Box::default()),
            MessageType::SportModeState => AnyMessage::SportModeState(Box::default()),
            MessageType::Request => AnyMessage::Request(Box::default()),
            MessageType::Response => AnyMessage::Response(Box::default()),
        }
    }
}
