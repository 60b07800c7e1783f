//! The one allocation per published sample that remains in the loops, reproduced and located.
//!
//! The loops' own code allocates nothing (`no_alloc.rs`); what `summary.json` reports as
//! `allocations_per_cycle` (about 1 per sample published: the plant 1, the controller 2) comes from
//! iceoryx2 0.10 itself. Every way to publish a sample (`loan_uninit`, `loan`, `send_copy`) creates
//! the sample's shared state with `ChunkMutSharedState::new`, which wraps it in the service's
//! `ArcThreadSafetyPolicy`; for `ipc::Service` that is `SingleThreaded`, whose `new` is an
//! `Rc::new`: one heap allocation per loan, freed at `send`. No configuration or API of 0.10 avoids
//! it. This test shows it with nothing of the project around it but a topic, and names the call
//! site from a backtrace, so that it fails (and says so) the day an iceoryx2 upgrade removes it.

use wmr_runtime::alloc_count::{
    CountingAllocator, allocations, take_traced_allocation, trace_next_allocation,
};
use wmr_runtime::{Topic, open_topic};
use wmr_shared_types::SensorSample;
use wmr_test_support::TestInstance;

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn every_loaned_sample_allocates_once_inside_iceoryx2() {
    let test = TestInstance::new("alloc-repro");
    let topic = open_topic::<SensorSample>(
        &test.node,
        &test.setup.instance,
        Topic::Sensor,
        test.setup.qos,
    )
    .expect("topic");
    let publisher = topic.publisher_builder().create().expect("publisher");
    let subscriber = topic
        .subscriber_builder()
        .buffer_size(2)
        .create()
        .expect("subscriber");
    // Warm-up: the first samples may set up connections.
    for _ in 0..16 {
        publisher.loan().expect("loan").send().expect("send");
        while let Ok(Some(_)) = subscriber.receive() {}
    }
    let samples = 1000u64;
    let before = allocations();
    for _ in 0..samples {
        let sample = publisher.loan().expect("loan");
        sample.send().expect("send");
    }
    let per_sample = (allocations() - before) as f64 / samples as f64;
    let received = std::iter::from_fn(|| subscriber.receive().ok().flatten()).count();
    assert!(received >= 1);
    // `send_copy` takes the same path.
    let before = allocations();
    for _ in 0..samples {
        publisher
            .send_copy(SensorSample::default())
            .expect("send_copy");
    }
    let per_copy = (allocations() - before) as f64 / samples as f64;
    assert_eq!(
        (per_sample, per_copy),
        (1.0, 1.0),
        "iceoryx2 no longer allocates once per sample: update allocations_per_cycle's documentation"
    );
    trace_next_allocation();
    let sample = publisher.loan().expect("loan");
    let trace = take_traced_allocation().expect("the loan allocated");
    sample.send().expect("send");
    println!("the allocation of a loan:\n{trace}");
    assert!(
        trace.contains("chunk_mut_shared_state")
            && trace.contains("RcInner")
            && trace.contains("loan_uninit"),
        "the allocation comes from elsewhere than iceoryx2's per-sample shared state:\n{trace}"
    );
}
