//! The viewer layout: one tab per episode; cameras on top, signals with event spans below,
//! text on the side. Sent into the recording, so the file opens readable with no manual layout.

use anyhow::Result;
use rerun::blueprint::{
    Blueprint, BlueprintActivation, ContainerLike, Horizontal, Spatial2DView, StateTimelineView,
    Tabs, TextDocumentView, TextLogView, TimePanel, TimeSeriesView, Vertical,
};
use rerun::{EntityPath, RecordingStream};

/// What one episode logged, for its tab.
#[derive(Clone, Debug)]
pub struct EpisodeLayout {
    pub prefix: EntityPath,
    pub cameras: Vec<EntityPath>,
    pub has_signals: bool,
    pub has_labels: bool,
    pub has_rules: bool,
}

fn q(p: &EntityPath, tail: &str) -> String {
    format!("{p}/{tail}")
}

/// The tab of one episode.
pub fn episode_tab(l: &EpisodeLayout) -> ContainerLike {
    let p = &l.prefix;
    let name = p.to_string().trim_start_matches('/').to_string();
    let cams: Vec<ContainerLike> = l
        .cameras
        .iter()
        .map(|c| {
            let short = c
                .last()
                .map(|x| x.unescaped_str().to_string())
                .unwrap_or_default();
            Spatial2DView::new(short).with_origin(c.clone()).into()
        })
        .collect();
    let mut plots: Vec<ContainerLike> = Vec::new();
    let mut shares = Vec::new();
    if l.has_signals {
        plots.push(
            TimeSeriesView::new("signals + event windows")
                .with_origin(p.clone())
                .with_contents([
                    q(p, "signals"),
                    q(p, "labels/windows"),
                    q(p, "labels/detections"),
                ])
                .into(),
        );
        shares.push(3.0);
    }
    if l.has_labels {
        plots.push(
            StateTimelineView::new("event spans")
                .with_origin(p.clone())
                .with_contents([q(p, "labels/phase")])
                .into(),
        );
        shares.push(1.0);
        plots.push(
            TimeSeriesView::new("event id")
                .with_origin(p.clone())
                .with_contents([q(p, "labels/event_id"), q(p, "labels/detections")])
                .into(),
        );
        shares.push(1.0);
    }
    if l.has_rules {
        plots.push(
            TimeSeriesView::new("rule quantities")
                .with_origin(p.clone())
                .with_contents([q(p, "rules/**")])
                .into(),
        );
        shares.push(2.0);
    }
    plots.push(
        TimeSeriesView::new("raw state/action")
            .with_origin(p.clone())
            .with_contents([q(p, "raw")])
            .into(),
    );
    shares.push(2.0);
    let text = Vertical::new([
        TextDocumentView::new("History")
            .with_origin(p.clone())
            .with_contents([q(p, "history")])
            .into(),
        TextLogView::new("events, History, warnings")
            .with_origin(p.clone())
            .with_contents([q(p, "log/**")])
            .into(),
    ])
    .with_row_shares([1.0, 5.0]);
    let below = Horizontal::new([
        Vertical::new(plots).with_row_shares(shares).into(),
        text.into(),
    ])
    .with_column_shares([3.0, 1.0]);
    let mut rows: Vec<ContainerLike> = Vec::new();
    let mut row_shares = Vec::new();
    if !cams.is_empty() {
        rows.push(Horizontal::new(cams).into());
        row_shares.push(2.0);
    }
    rows.push(below.into());
    row_shares.push(3.0);
    Vertical::new(rows)
        .with_row_shares(row_shares)
        .with_name(name)
        .into()
}

/// Sends the layout into the recording and makes it active and default.
pub fn send(rec: &RecordingStream, episodes: &[EpisodeLayout]) -> Result<()> {
    let tabs: Vec<ContainerLike> = episodes.iter().map(episode_tab).collect();
    let bp = Blueprint::new(Tabs::new(tabs))
        .with_auto_views(false)
        .with_auto_layout(false)
        .with_time_panel(TimePanel::new().with_timeline("frame_index"));
    bp.send(
        rec,
        BlueprintActivation {
            make_active: true,
            make_default: true,
        },
    )?;
    Ok(())
}
