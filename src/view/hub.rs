//! The events' hub: what a session publishes, sent on to every watcher, and
//! kept as a snapshot for one who joins late (the session's `begin`, every
//! keyframe's points within the budget, the path, the latest status,
//! pictures and frame, the adjustment and the end).
//!
//! Publishing never waits for a watcher: the events go into a bounded
//! broadcast queue, and a watcher that falls more than its length behind is
//! dropped (its browser reconnects and starts again from a snapshot). The
//! lock is held only to update the snapshot and to queue, never while
//! anything is written to a socket.

use std::collections::VecDeque;
use std::sync::{Arc, Mutex, MutexGuard};

use tokio::sync::broadcast;

use crate::events::{Event, ImageKind, PathEntry, PathEvent, PointsEvent};

/// One event, serialised once for every watcher.
#[derive(Debug, Clone, PartialEq)]
pub struct Message {
    pub kind: &'static str,
    /// The event's data, JSON.
    pub data: String,
}

impl Message {
    pub fn of(event: &Event) -> Arc<Self> {
        Arc::new(Self {
            kind: event.kind(),
            data: event.data_json(),
        })
    }

    /// As a Server-Sent Event.
    pub fn sse(&self) -> String {
        format!("event: {}\ndata: {}\n\n", self.kind, self.data)
    }

    /// As one line of the control socket's `watch` stream.
    pub fn line(&self) -> String {
        format!("{{\"event\":\"{}\",\"data\":{}}}\n", self.kind, self.data)
    }
}

/// What the hub keeps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HubLimits {
    /// Keyframe points kept for late joiners; past it, the oldest
    /// keyframes are thinned (every other point), then dropped.
    pub points_budget: usize,
    /// Frames of the path kept; past it, the older half is thinned.
    pub path_budget: usize,
    /// Events queued for each watcher before a slow one is dropped.
    pub queue: usize,
}

impl Default for HubLimits {
    fn default() -> Self {
        Self {
            points_budget: 2_000_000,
            path_budget: 200_000,
            queue: 1024,
        }
    }
}

/// A keyframe that has been thinned this often keeps fewer points than
/// this and is dropped next.
const FEWEST_POINTS: usize = 32;

#[derive(Default)]
struct Snapshot {
    begin: Option<Arc<Message>>,
    points: VecDeque<(PointsEvent, Arc<Message>)>,
    points_held: usize,
    /// The next keyframe to thin, counted from the oldest.
    thin_next: usize,
    path: Vec<PathEntry>,
    frame: Option<Arc<Message>>,
    status: Option<Arc<Message>>,
    colour: Option<Arc<Message>>,
    depth: Option<Arc<Message>>,
    adjusted: Option<Arc<Message>>,
    end: Option<Arc<Message>>,
}

/// The hub; shared by the publisher and the servers.
pub struct Hub {
    snapshot: Mutex<Snapshot>,
    limits: HubLimits,
    sender: broadcast::Sender<Arc<Message>>,
}

impl Hub {
    pub fn new(limits: HubLimits) -> Arc<Self> {
        let (sender, _) = broadcast::channel(limits.queue.max(16));
        Arc::new(Self {
            snapshot: Mutex::new(Snapshot::default()),
            limits,
            sender,
        })
    }

    fn lock(&self) -> MutexGuard<'_, Snapshot> {
        self.snapshot
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }

    /// Keeps what a late joiner needs of `event` and sends it to every watcher.
    pub fn publish(&self, event: &Event) {
        let message = Message::of(event);
        let mut s = self.lock();
        match event {
            Event::Begin(_) => {
                let status = s.status.take();
                *s = Snapshot {
                    begin: Some(Arc::clone(&message)),
                    status,
                    ..Snapshot::default()
                };
            }
            Event::Frame(f) => {
                s.path.push(PathEntry::from(f));
                if s.path.len() > self.limits.path_budget.max(2) {
                    thin_path(&mut s.path);
                }
                s.frame = Some(Arc::clone(&message));
            }
            Event::Points(p) => {
                s.points_held += p.len();
                s.points.push_back((p.clone(), Arc::clone(&message)));
                self.keep_points_within_budget(&mut s);
            }
            Event::Image(i) => match i.kind {
                ImageKind::Colour => s.colour = Some(Arc::clone(&message)),
                ImageKind::Depth => s.depth = Some(Arc::clone(&message)),
            },
            Event::Status(_) => s.status = Some(Arc::clone(&message)),
            Event::Path(p) => s.path.clone_from(&p.frames),
            Event::Adjusted(_) => s.adjusted = Some(Arc::clone(&message)),
            Event::End(_) => s.end = Some(Arc::clone(&message)),
        }
        // No watcher: nothing to do.
        let _ = self.sender.send(message);
    }

    /// Thins the keyframes from the oldest, one after another and round
    /// again, until the points fit.
    fn keep_points_within_budget(&self, s: &mut Snapshot) {
        while s.points_held > self.limits.points_budget && !s.points.is_empty() {
            // The newest keyframe last: it has just been drawn.
            if s.thin_next + 1 >= s.points.len() {
                s.thin_next = 0;
            }
            let k = s.thin_next;
            let (old, _) = &s.points[k];
            let before = old.len();
            if before < FEWEST_POINTS {
                s.points.remove(k);
                s.points_held -= before;
                continue;
            }
            let thinned = old.thinned();
            s.points_held -= before - thinned.len();
            let message = Message::of(&Event::Points(thinned.clone()));
            s.points[k] = (thinned, message);
            s.thin_next = k + 1;
        }
    }

    /// The snapshot as events, and a receiver for every event after it: no
    /// event is missed or seen twice between the two.
    pub fn subscribe(&self) -> (Vec<Arc<Message>>, broadcast::Receiver<Arc<Message>>) {
        let s = self.lock();
        let mut out = Vec::with_capacity(s.points.len() + 8);
        out.extend(s.begin.iter().cloned());
        out.extend(s.points.iter().map(|(_, m)| Arc::clone(m)));
        // The path but its last frame, which comes whole as the `frame`
        // event below: each frame reaches a late joiner once.
        let shown = s.path.len() - usize::from(s.frame.is_some() && !s.path.is_empty());
        if shown > 0 {
            out.push(Message::of(&Event::Path(PathEvent {
                frames: s.path[..shown].to_vec(),
            })));
        }
        for m in [
            &s.adjusted,
            &s.status,
            &s.colour,
            &s.depth,
            &s.frame,
            &s.end,
        ] {
            out.extend(m.iter().cloned());
        }
        let receiver = self.sender.subscribe();
        (out, receiver)
    }

    /// Keyframe points held for late joiners.
    pub fn points_held(&self) -> usize {
        self.lock().points_held
    }

    /// Watchers connected now.
    pub fn watchers(&self) -> usize {
        self.sender.receiver_count()
    }
}

/// Every other entry of the path's older half.
fn thin_path(path: &mut Vec<PathEntry>) {
    let half = path.len() / 2;
    let mut kept: Vec<PathEntry> = path[..half].iter().step_by(2).copied().collect();
    kept.extend_from_slice(&path[half..]);
    *path = kept;
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::events::{Begin, FrameEvent, Placed, StatusEvent, TrackingState};

    fn frame(index: usize) -> Event {
        Event::Frame(FrameEvent {
            index,
            time: index as f64 / 30.0,
            state: TrackingState::Tracking,
            pose: Placed::of(&nalgebra::Isometry3::translation(
                index as f64 * 0.01,
                0.0,
                0.0,
            )),
            inliers: Some(100),
            icp_rmse_mm: Some(4.0),
            method: "coarse_icp".into(),
            fps: 30.0,
            drops: 0,
            frames_in: index as u64 + 1,
            elapsed_s: index as f64 / 30.0,
        })
    }

    fn points(index: usize, n: usize) -> Event {
        Event::Points(PointsEvent {
            index,
            pose: Placed::of(&nalgebra::Isometry3::identity()),
            xyz_mm: vec![1000; 3 * n],
            rgb: vec![128; 3 * n],
        })
    }

    fn begin() -> Event {
        Event::Begin(Begin {
            session: "s".into(),
            live: false,
            frames: None,
        })
    }

    fn kinds(messages: &[Arc<Message>]) -> Vec<&'static str> {
        messages.iter().map(|m| m.kind).collect()
    }

    #[test]
    fn a_late_joiner_gets_the_path_and_the_points_then_every_later_event() {
        let hub = Hub::new(HubLimits::default());
        hub.publish(&begin());
        for k in 0..10 {
            hub.publish(&frame(k));
            if k % 5 == 0 {
                hub.publish(&points(k, 100));
            }
        }
        let (snapshot, mut later) = hub.subscribe();
        assert_eq!(
            kinds(&snapshot),
            ["begin", "points", "points", "path", "frame"]
        );
        let path: PathEvent = serde_json::from_str(&snapshot[3].data).unwrap();
        assert_eq!(
            path.frames.iter().map(|f| f.index).collect::<Vec<_>>(),
            (0..9).collect::<Vec<_>>(),
            "the last frame comes as itself"
        );
        assert!(snapshot[4].data.contains("\"index\":9"));
        hub.publish(&frame(10));
        let next = later.try_recv().unwrap();
        assert_eq!(next.kind, "frame");
        assert!(next.data.contains("\"index\":10"), "{}", next.data);
        assert!(later.try_recv().is_err(), "nothing else, nothing twice");
    }

    #[test]
    fn a_new_session_clears_the_last_one_but_keeps_the_status() {
        let hub = Hub::new(HubLimits::default());
        hub.publish(&Event::Status(StatusEvent {
            session: None,
            state: "idle".into(),
            device: None,
            disk_free_mb: Some(1),
            last_error: None,
        }));
        hub.publish(&begin());
        hub.publish(&frame(0));
        hub.publish(&points(0, 10));
        hub.publish(&begin());
        let (snapshot, _) = hub.subscribe();
        assert_eq!(kinds(&snapshot), ["begin", "status"]);
        assert_eq!(hub.points_held(), 0);
    }

    #[test]
    fn points_past_the_budget_thin_the_oldest_keyframes_first_then_drop_them() {
        let hub = Hub::new(HubLimits {
            points_budget: 1000,
            ..HubLimits::default()
        });
        for k in 0..5 {
            hub.publish(&points(k, 400));
            assert!(hub.points_held() <= 1000, "{}", hub.points_held());
        }
        let (snapshot, _) = hub.subscribe();
        let held: Vec<(usize, usize)> = snapshot
            .iter()
            .map(|m| serde_json::from_str::<PointsEvent>(&m.data).unwrap())
            .map(|p| (p.index, p.len()))
            .collect();
        // The newest keyframe whole, the older ones thinned, none lost yet.
        assert_eq!(held.len(), 5, "{held:?}");
        assert_eq!(held.last(), Some(&(4, 400)));
        assert!(held[0].1 < 400, "{held:?}");
        for _ in 0..200 {
            hub.publish(&points(9, 400));
        }
        assert!(hub.points_held() <= 1000);
    }

    #[test]
    fn a_long_path_is_thinned_in_its_older_half() {
        let hub = Hub::new(HubLimits {
            path_budget: 100,
            ..HubLimits::default()
        });
        for k in 0..1000 {
            hub.publish(&frame(k));
        }
        let (snapshot, _) = hub.subscribe();
        let path: PathEvent = serde_json::from_str(&snapshot[0].data).unwrap();
        assert!(path.frames.len() <= 100);
        assert_eq!(path.frames.last().unwrap().index, 998, "the newest kept");
        assert!(path.frames.windows(2).all(|w| w[0].index < w[1].index));
    }

    #[test]
    fn a_watcher_that_falls_behind_the_queue_is_told_so_and_the_publisher_never_waits() {
        let hub = Hub::new(HubLimits {
            queue: 16,
            ..HubLimits::default()
        });
        let (_, mut slow) = hub.subscribe();
        for k in 0..1000 {
            hub.publish(&frame(k));
        }
        assert!(matches!(
            slow.try_recv(),
            Err(broadcast::error::TryRecvError::Lagged(_))
        ));
    }
}
