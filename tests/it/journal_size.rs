//! The session journal keeps every host frame, reply, action and sample, and thins the
//! nodes' streamed telemetry and poses (issue 18: 5 MB a minute before).

use wirecal::session::journal::{
    Direction, Entry, Journal, STREAM_EVERY, StreamThinner, read_journal,
};

fn tlm(node: u8, seq: u32, mode: &str, faults: u16) -> String {
    format!("$0,{node},{seq},TLM,{seq}000,2.5,0,50.0,{mode},{faults}*0000")
}

#[test]
fn streamed_frames_are_thinned_per_node_but_state_changes_are_kept() {
    let mut s = StreamThinner::default();
    // 50 Hz from two nodes for 2 s: five a second each are kept.
    let mut kept = [0usize; 2];
    for k in 0..100u32 {
        let t = f64::from(k) * 0.02;
        for node in 1..=2u8 {
            if s.keep(0, &tlm(node, k, "TEN", 0), t) {
                kept[usize::from(node - 1)] += 1;
            }
        }
    }
    let expected = (2.0 / STREAM_EVERY) as usize;
    for n in kept {
        assert!((expected..=expected + 1).contains(&n), "{kept:?}");
    }
    // A change of mode or faults is kept at once, whatever the time.
    assert!(s.keep(0, &tlm(1, 200, "IDLE", 0), 2.001));
    assert!(s.keep(0, &tlm(1, 201, "IDLE", 1), 2.002));
    assert!(!s.keep(0, &tlm(1, 202, "IDLE", 1), 2.003));
    // Another port is another node.
    assert!(s.keep(1, &tlm(1, 203, "IDLE", 1), 2.004));
    // Poses are thinned too; replies, faults and anything else are not.
    assert!(s.keep(0, "$0,100,1,POSE,1,0,0,1,0,0,0*0000", 2.0));
    assert!(!s.keep(0, "$0,100,2,POSE,1,0,0,1,0,0,0*0000", 2.01));
    for _ in 0..3 {
        assert!(s.keep(0, "$0,1,7,VAL,speed.max,0.5*0000", 2.01));
        assert!(s.keep(0, "garbage", 2.01));
    }
}

#[test]
fn every_host_frame_and_reply_is_journaled() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.jsonl");
    let mut j = Journal::open(&path).unwrap();
    for k in 0..200u32 {
        j.record_frame(Direction::Tx, 0, &format!("$1,255,{k},POS,2.5*0000"))
            .unwrap();
        j.record_frame(Direction::Rx, 0, &format!("$255,1,{k},ACK*0000"))
            .unwrap();
        j.record_frame(Direction::Rx, 0, &tlm(1, k, "POS", 0))
            .unwrap();
    }
    j.sync().unwrap();
    drop(j);
    let c = read_journal(&path).unwrap();
    let count = |f: &dyn Fn(&Entry) -> bool| c.records.iter().filter(|(_, r)| f(&r.entry)).count();
    assert_eq!(count(&|e| matches!(e, Entry::Tx { .. })), 200);
    assert_eq!(
        count(&|e| matches!(e, Entry::Rx { line, .. } if line.contains(",ACK"))),
        200
    );
    let telemetry = count(&|e| matches!(e, Entry::Rx { line, .. } if line.contains(",TLM,")));
    // Thinned (deterministically so in the test above), never dropped altogether.
    assert!(telemetry >= 1, "{telemetry}");
}
