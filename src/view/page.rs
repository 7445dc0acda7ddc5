//! The live view's page: one HTML document with its style and script
//! inside (`page/index.html`, `page/view.css`, `page/view.js`, all
//! kinectd's own: plain WebGL, no library), so that nothing is fetched.
//!
//! Plain WebGL rather than three.js: the page draws points, lines and one
//! frustum, for which a scene graph adds 600 KB to the binary and a
//! vendored library to keep current, and nothing the view needs.

const HTML: &str = include_str!("page/index.html");
const STYLE: &str = include_str!("page/view.css");
const SCRIPT: &str = include_str!("page/view.js");

/// The page, for a browser that draws at most `page_points` points.
pub fn html(page_points: usize) -> String {
    HTML.replacen("/*STYLE*/", STYLE, 1).replacen(
        "/*SCRIPT*/",
        &SCRIPT.replacen("__PAGE_POINTS__", &page_points.to_string(), 1),
        1,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_page_holds_its_style_and_script_and_refers_to_nothing_outside() {
        let page = html(1234);
        assert!(page.contains("new EventSource('/events'"));
        assert!(page.contains("Number('1234')"));
        assert!(!page.contains("/*SCRIPT*/") && !page.contains("/*STYLE*/"));
        for outside in ["http://", "https://", "src=\"/", "href=", "@import", "url("] {
            assert!(!page.contains(outside), "the page refers to {outside}");
        }
    }

    #[test]
    fn the_page_colours_and_names_every_tracking_state() {
        use crate::events::TrackingState;
        for state in [
            TrackingState::Tracking,
            TrackingState::Weak,
            TrackingState::Lost,
            TrackingState::Relocalised,
        ] {
            let name = state.name();
            assert!(
                SCRIPT.contains(&format!(" {name}: [")),
                "no colour for {name}"
            );
            assert!(
                SCRIPT.contains(&format!(" {name}: '")),
                "no banner for {name}"
            );
            assert!(
                STYLE.contains(&format!("header.{name} ")),
                "no style for {name}"
            );
        }
    }
}
