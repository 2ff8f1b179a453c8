//! Fuzzes the RTDE decoder: any byte stream, read as packages in both directions and as data of
//! a recipe that covers every type, must never panic.
#![no_main]

use libfuzzer_sys::fuzz_target;
use ur_link::rtde::codec::{ClientPackage, ControllerPackage, FrameReader, PROTOCOL_V1, PROTOCOL_V2, Recipe};
use ur_link::rtde::types::{RtdeType, Value};

fuzz_target!(|data: &[u8]| {
    let recipe = Recipe::new(1, RtdeType::ALL.iter().map(|t| t.name().to_string()).collect(), RtdeType::ALL.to_vec());
    let mut values = [Value::Bool(false); 10];
    for version in [PROTOCOL_V1, PROTOCOL_V2] {
        let mut reader = FrameReader::new();
        let mut src = data;
        loop {
            match reader.read_newest(&mut src, b'U') {
                Ok((t, payload, _)) => {
                    let _ = ClientPackage::decode(t, payload, version);
                    let _ = ControllerPackage::decode(t, payload, version);
                    let _ = recipe.decode_values(payload, &mut values);
                    if let Some((_, rest)) = payload.split_first() {
                        let _ = recipe.decode_values(rest, &mut values);
                    }
                }
                Err(ur_link::rtde::RtdeError::Closed) => break,
                Err(_) => {
                    if reader.buffered() == 0 && src.is_empty() {
                        break;
                    }
                }
            }
        }
    }
});
