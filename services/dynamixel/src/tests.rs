//! The framing against the packets printed in the e-Manual's Protocol 2.0 page.

use super::*;

fn hex(text: &str) -> Vec<u8> {
    text.split_whitespace()
        .map(|b| u8::from_str_radix(b, 16).expect("hex"))
        .collect()
}

#[test]
fn the_crc_is_the_manuals() {
    // CRC-16/UMTS's check value, and the Ping example's CRC (0x19, 0x4E).
    assert_eq!(crc16(b"123456789"), 0xFEE8);
    assert_eq!(crc16(&hex("FF FF FD 00 01 03 00 01")), 0x4E19);
}

#[test]
fn every_instruction_used_is_built_as_the_manual_prints_it() {
    let cases = [
        (Packet::ping(1), "FF FF FD 00 01 03 00 01 19 4E"),
        (Packet::ping(BROADCAST_ID), "FF FF FD 00 FE 03 00 01 31 42"),
        (
            Packet::read(1, 132, 4),
            "FF FF FD 00 01 07 00 02 84 00 04 00 1D 15",
        ),
        (
            Packet::write(1, 116, &512u32.to_le_bytes()).expect("write"),
            "FF FF FD 00 01 09 00 03 74 00 00 02 00 00 CA 89",
        ),
        (
            Packet::sync_read(132, 4, &[1, 2]).expect("sync read"),
            "FF FF FD 00 FE 09 00 82 84 00 04 00 01 02 CE FA",
        ),
        (
            Packet::sync_write(116, &[(1, 150u32.to_le_bytes()), (2, 170u32.to_le_bytes())])
                .expect("sync write"),
            "FF FF FD 00 FE 11 00 83 74 00 04 00 01 96 00 00 00 02 AA 00 00 00 82 87",
        ),
        (
            Packet::instruction(1, instruction::REBOOT, &[]).expect("reboot"),
            "FF FF FD 00 01 03 00 08 2F 4E",
        ),
    ];
    for (packet, manual) in cases {
        assert_eq!(packet.as_bytes(), hex(manual).as_slice(), "{manual}");
    }
}

#[test]
fn the_manuals_status_packets_are_built_and_taken_apart() {
    let cases: [(u8, &[u8], &str); 4] = [
        (
            1,
            &[0x06, 0x04, 0x26],
            "FF FF FD 00 01 07 00 55 00 06 04 26 65 5D",
        ),
        (
            2,
            &[0x06, 0x04, 0x26],
            "FF FF FD 00 02 07 00 55 00 06 04 26 6F 6D",
        ),
        (
            1,
            &[0xA6, 0, 0, 0],
            "FF FF FD 00 01 08 00 55 00 A6 00 00 00 8C C0",
        ),
        (1, &[], "FF FF FD 00 01 04 00 55 00 A1 0C"),
    ];
    for (id, params, manual) in cases {
        let mut bytes = hex(manual);
        assert_eq!(
            Packet::status(id, 0, params).expect("status").as_bytes(),
            bytes.as_slice()
        );
        let status = parse_status(&mut bytes).expect(manual);
        assert_eq!((status.id, status.error, status.params), (id, 0, params));
    }
    // Sync Read's second answer: Present Position 2079 of id 2.
    let mut id2 = hex("FF FF FD 00 02 08 00 55 00 1F 08 00 00 BA BE");
    let status = parse_status(&mut id2).expect("id 2");
    assert_eq!(
        i32::from_le_bytes(status.params.try_into().expect("4")),
        2079
    );
}

#[test]
fn byte_stuffing_is_added_and_removed() {
    // A Write whose data holds FF FF FD: a FD is added after it, the length counts it, the
    // receiver drops it after the CRC check.
    let data = [0xFF, 0xFF, 0xFD, 0x01];
    let packet = Packet::write(1, 224, &data).expect("write");
    let bytes = packet.as_bytes();
    assert_eq!(&bytes[8..15], &[0xE0, 0x00, 0xFF, 0xFF, 0xFD, 0xFD, 0x01]);
    assert_eq!(u16::from_le_bytes([bytes[5], bytes[6]]), 10, "7 params + 3");
    let mut received = bytes.to_vec();
    let frame = parse(&mut received).expect("parse");
    assert_eq!(frame.fields, &[0xE0, 0x00, 0xFF, 0xFF, 0xFD, 0x01]);
    // FF FF FD FD in the data: stuffed to FF FF FD FD FD, and back.
    let data = [0xFF, 0xFF, 0xFD, 0xFD];
    let mut received = Packet::status(3, 0, &data)
        .expect("status")
        .as_bytes()
        .to_vec();
    assert_eq!(received.len(), status_len(4) + 1);
    assert_eq!(parse_status(&mut received).expect("status").params, &data);
    // Two patterns back to back.
    let data = [0xFF, 0xFF, 0xFD, 0xFF, 0xFF, 0xFD];
    let mut received = Packet::status(3, 0, &data)
        .expect("status")
        .as_bytes()
        .to_vec();
    assert_eq!(received.len(), status_len(6) + 2);
    assert_eq!(parse_status(&mut received).expect("status").params, &data);
}

#[test]
fn a_bad_packet_is_refused_with_the_reason() {
    let mut bytes = hex("FF FF FD 00 01 07 00 55 00 06 04 26 65 5D");
    bytes[10] ^= 1;
    assert!(matches!(
        parse_status(&mut bytes),
        Err(FrameError::Crc { .. })
    ));
    let mut short = hex("FF FF FD 00 01 07 00 55 00 06");
    assert_eq!(
        parse_status(&mut short),
        Err(FrameError::Short {
            got: 10,
            needed: 14
        })
    );
    let mut not_status = Packet::ping(1).as_bytes().to_vec();
    assert_eq!(
        parse_status(&mut not_status),
        Err(FrameError::NotStatus { got: 1 })
    );
    let mut garbage = hex("00 FF FD 00 01 03 00 01 19 4E");
    assert_eq!(parse(&mut garbage), Err(FrameError::Header));
    assert_eq!(find_header(&hex("12 34 FF FF FD 00 01")), 2);
    assert_eq!(find_header(&hex("12 34 FF")), 2, "a header may be starting");
    assert_eq!(find_header(&hex("12 34")), 2);
}

#[test]
fn the_pwm_scaling_clamps_to_the_limit() {
    use xseries::*;
    assert_eq!(goal_pwm_for(6.0, 12.0, 885), 443);
    assert_eq!(goal_pwm_for(-30.0, 12.0, 885), -885);
    assert_eq!(goal_pwm_for(12.0, 12.0, 600), 600);
    assert_eq!(goal_pwm_for(f64::NAN, 12.0, 885), 0);
    assert!((voltage_of_pwm(885, 12.0) - 12.0).abs() < 1e-12);
    assert!((velocity_rad_s(100) - 100.0 * 0.229 * std::f64::consts::TAU / 60.0).abs() < 1e-12);
    assert_eq!(baud_of(3), Some(1_000_000));
    assert_eq!(baud_of(8), None);
}
