//! Helpers of the tests that talk to a running service: timeouts, ports, a Zenoh peer.

use std::future::IntoFuture;
use std::time::Duration;

/// The timeout of every await in the service tests.
pub const T: Duration = Duration::from_secs(30);

/// Awaits `f`, failing the test after [`T`].
pub async fn t<F: IntoFuture>(f: F) -> F::Output {
    tokio::time::timeout(T, f).await.expect("timed out")
}

/// A loopback port free at the time of asking.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A Zenoh peer of the test's own, connected to the service's endpoint, once the service shows
/// up as a connected peer.
pub async fn zenoh_peer(endpoint: &str) -> zenoh::Session {
    let config = tracker::service::zenoh::peer_of(zenoh::Config::default(), endpoint).unwrap();
    let z = t(zenoh::open(config)).await.unwrap();
    t(async {
        while t(z.info().peers_zid()).await.next().is_none() {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    })
    .await;
    z
}
