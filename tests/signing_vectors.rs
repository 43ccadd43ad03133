//! MAVLink 2 signing against an independent implementation: pymavlink (2.4.50, installed under
//! `target/pydeps` by the test) signs frames that our decoder and `Signing::check` must accept,
//! and rejects when a byte changes; frames our `Signing::sign` makes must verify in pymavlink.

mod common;

use ganpd::mav::codec::{Decoded, Decoder, encode};
use ganpd::mav::signing::{Refused, Signing};
use mavlink::dialects::common::*;

const KEY: [u8; 32] = {
    let mut k = [0u8; 32];
    let mut i = 0;
    while i < 32 {
        k[i] = i as u8 * 7 + 3;
        i += 1;
    }
    k
};

fn python(script: &str, args: &[String]) -> serde_json::Value {
    let args: Vec<&std::ffi::OsStr> = args.iter().map(|a| a.as_ref()).collect();
    let path = common::pydeps::pythonpath("pymavlink", "pymavlink==2.4.50");
    common::pydeps::run_script(script, &args, &path)
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

fn unhex(s: &str) -> Vec<u8> {
    (0..s.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
        .collect()
}

const KEY_PY: &str = "bytes((i * 7 + 3) % 256 for i in range(32))";

#[test]
fn pymavlink_signed_frames_verify_here() {
    let script = format!(
        r#"
import json
from pymavlink.dialects.v20 import common as m
class Sink:
    def __init__(self): self.buf = b""
    def write(self, b): self.buf += b
out = Sink()
mav = m.MAVLink(out, srcSystem=1, srcComponent=1)
mav.signing.secret_key = {KEY_PY}
mav.signing.link_id = 3
mav.signing.timestamp = 123456789
mav.signing.sign_outgoing = True
frames = []
mav.heartbeat_send(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, 157, 393216, m.MAV_STATE_ACTIVE)
frames.append(out.buf.hex()); out.buf = b""
mav.command_ack_send(176, 0)
frames.append(out.buf.hex()); out.buf = b""
mav.local_position_ned_send(1000, 1.5, -2.25, -1.5, 0.1, 0.2, 0.0)
frames.append(out.buf.hex())
print(json.dumps(frames))
"#
    );
    let frames: Vec<String> = serde_json::from_value(python(&script, &[])).unwrap();
    assert_eq!(frames.len(), 3);
    let mut rx = Signing::new(KEY, 0, 0, false);
    let mut decoded = Vec::new();
    for f in &frames {
        let bytes = unhex(f);
        let mut d = Decoder::new();
        d.push(&bytes);
        let Some(Decoded::Frame(fr)) = d.next(true) else {
            panic!("pymavlink's frame {f} did not decode")
        };
        assert!(fr.signed && fr.v2, "{f}");
        assert_eq!(fr.raw, bytes);
        assert_eq!(rx.check(&fr.raw, true), Ok(()), "{f}");
        decoded.push(fr.msg.clone());
        // The same frame again is a replay; one signature byte changed is a bad signature.
        assert_eq!(rx.check(&fr.raw, true), Err(Refused::Replay));
        let mut bad = fr.raw.clone();
        let n = bad.len();
        bad[n - 3] ^= 0x10;
        assert_eq!(rx.check(&bad, true), Err(Refused::BadSignature));
    }
    match &decoded[0] {
        MavMessage::HEARTBEAT(h) => {
            assert_eq!(h.custom_mode, 393216);
            assert_eq!(h.autopilot, MavAutopilot::MAV_AUTOPILOT_PX4);
        }
        m => panic!("{m:?}"),
    }
    match &decoded[2] {
        MavMessage::LOCAL_POSITION_NED(p) => {
            assert_eq!((p.x, p.y, p.z), (1.5, -2.25, -1.5));
        }
        m => panic!("{m:?}"),
    }
    // With another key nothing verifies.
    let mut other = Signing::new([9u8; 32], 0, 0, false);
    let raw = unhex(&frames[0]);
    assert_eq!(other.check(&raw, true), Err(Refused::BadSignature));
}

#[test]
fn our_signed_frames_verify_in_pymavlink() {
    let mut tx = Signing::new(KEY, 5, 1_000_000, false);
    let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    });
    let vision = MavMessage::VISION_POSITION_ESTIMATE(VISION_POSITION_ESTIMATE_DATA {
        usec: 42_000_000,
        x: 12.5,
        y: -3.25,
        z: -1.5,
        ..Default::default()
    });
    let mut good = Vec::new();
    for (seq, m) in [(0u8, &hb), (1, &vision)] {
        let mut f = encode(1, 191, seq, m);
        tx.sign(&mut f, 2_000_000);
        good.push(hex(&f));
    }
    let mut tampered = unhex(&good[1]);
    tampered[12] ^= 0x01; // a payload byte: the CRC and the signature no longer match
    let mut bad_sig = unhex(&good[0]);
    let n = bad_sig.len();
    bad_sig[n - 1] ^= 0x01;
    let script = format!(
        r#"
import json, sys
from pymavlink.dialects.v20 import common as m
rx = m.MAVLink(None)
rx.signing.secret_key = {KEY_PY}
rx.signing.sign_outgoing = False
res = []
for h in sys.argv[1:]:
    try:
        msgs = rx.parse_buffer(bytes.fromhex(h)) or []
        res.append([x.get_type() + ":" + str(int(x._signed)) for x in msgs])
    except Exception as e:
        res.append(["error:" + type(e).__name__])
print(json.dumps({{"res": res, "good": rx.signing.goodsig_count, "bad": rx.signing.badsig_count}}))
"#
    );
    let args = vec![
        good[0].clone(),
        good[1].clone(),
        hex(&tampered),
        hex(&bad_sig),
    ];
    let v = python(&script, &args);
    let res: Vec<Vec<String>> = serde_json::from_value(v["res"].clone()).unwrap();
    assert_eq!(res[0], vec!["HEARTBEAT:1".to_string()], "{v}");
    assert_eq!(
        res[1],
        vec!["VISION_POSITION_ESTIMATE:1".to_string()],
        "{v}"
    );
    assert!(
        !res[2].iter().any(|s| s.starts_with("VISION")),
        "a tampered frame was accepted: {v}"
    );
    assert!(
        !res[3].iter().any(|s| s.starts_with("HEARTBEAT")),
        "a frame with a bad signature was accepted: {v}"
    );
    assert_eq!(v["good"], 2, "{v}");
    assert!(v["bad"].as_u64().unwrap() >= 1, "{v}");
}
