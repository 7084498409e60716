//! Nothing acknowledged is lost: two real actors stream to a real learner that is
//! SIGKILLed at random moments, ten times, and resumed each time on the same address
//! (the actors reconnect by themselves and resend what was not acknowledged). At the
//! end every transition an actor saw acknowledged is stored in the learner exactly
//! once: per actor, stored = acknowledged, none dropped, and the replay in the final
//! checkpoint holds exactly the stored count.

mod distributed_support;

use std::io::BufRead;
use std::time::{Duration, Instant, SystemTime};

use distributed_support::*;

/// A small xorshift generator: the kill moments, reproducible from the printed seed.
struct Moments(u64);

impl Moments {
    /// Seconds in [lo, hi).
    fn next(&mut self, lo: f64, hi: f64) -> Duration {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        Duration::from_secs_f64(lo + (hi - lo) * (self.0 % 10_000) as f64 / 10_000.0)
    }
}

/// The `transitions` count in the header of the newest checkpoint's replay.
fn replay_transitions(run: &std::path::Path) -> u64 {
    let ck = run.join("checkpoints");
    let name = std::fs::read_to_string(ck.join("latest")).unwrap();
    let f = std::fs::File::open(ck.join(name.trim()).join("replay.bin")).unwrap();
    let mut header = String::new();
    std::io::BufReader::new(f).read_line(&mut header).unwrap();
    let h: serde_json::Value = serde_json::from_str(&header).unwrap();
    h["transitions"].as_u64().expect("a transitions count")
}

#[test]
fn acknowledged_chunks_survive_ten_sigkills_of_the_learner() {
    let seed =
        std::env::var("IQRL_CRASH_SEED").ok().and_then(|s| s.parse().ok()).unwrap_or_else(|| {
            SystemTime::now().duration_since(SystemTime::UNIX_EPOCH).unwrap().as_nanos() as u64
        }) | 1;
    println!("kill moments from IQRL_CRASH_SEED={seed}");
    let mut moments = Moments(seed);
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let run = d.join("run");
    let budget = 12_000; // 6000 agent steps, 12 episodes
    let (mut learner, addr) = learner(d, "learner0", "127.0.0.1:0", &fresh_args(&run, budget, &[]));
    let url = format!("http://{addr}");
    let actor = |name: &str| {
        let a = ["actor", "--learner", &url, "--chunk-steps", "20", "--give-up-after", "120"];
        spawn(d, name, &a.map(String::from))
    };
    let mut actors = [actor("a"), actor("b")];
    // The first kill once both actors stream; later ones at random moments of the run.
    wait_status(&run, &learner, Duration::from_secs(180), "both actors streaming", |s| {
        stored_of(s, 1) > 0 && stored_of(s, 2) > 0
    });
    let run_arg = run.display().to_string();
    let mut kills = 0;
    while kills < 10 {
        std::thread::sleep(moments.next(0.2, 2.5));
        if !learner.running() {
            break; // the run ended before all kills: asserted below
        }
        learner.signal(libc::SIGKILL);
        learner.wait(Duration::from_secs(10));
        kills += 1;
        let resume = ["--resume", &run_arg].map(String::from);
        let (l, again) =
            learner_of(std::path::Path::new(IQRL), d, &format!("learner{kills}"), &addr, &resume);
        assert_eq!(again, addr);
        learner = l;
        // Up again: it has replayed its journal.
        let end = Instant::now() + Duration::from_secs(60);
        while !learner.stderr().contains("replayed the ingest journal") {
            assert!(learner.running() && Instant::now() < end, "{}", learner.log_tail());
            std::thread::sleep(Duration::from_millis(50));
        }
    }
    assert_eq!(kills, 10, "the run ended after {kills} kills: make the budget larger");
    for a in actors.iter_mut() {
        assert!(a.wait(Duration::from_secs(400)).success(), "{}: {}", a.name, a.log_tail());
    }
    assert!(learner.wait(Duration::from_secs(60)).success(), "{}", learner.log_tail());
    let s = status(&run);
    assert!(st(&s, "env_steps") >= budget, "{s}");
    assert_eq!(st(&s, "dropped_transitions"), 0, "no stream lost continuity: {s}");
    let mut acked_total = 0;
    for a in &actors {
        let sum = a.summary();
        let (id, acked) = (sum["actor_id"].as_u64().unwrap(), sum["acked_transitions"].as_u64());
        let acked = acked.unwrap();
        assert_eq!(stored_of(&s, id), acked, "actor {id}: stored = acknowledged\n{s}\n{sum}");
        assert!(sum["reconnects"].as_u64().unwrap() >= 5, "{sum}");
        acked_total += acked;
    }
    assert_eq!(st(&s, "agent_steps"), acked_total, "{s}");
    assert_eq!(replay_transitions(&run), acked_total, "the replay holds each one once");
}
