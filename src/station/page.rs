//! The page: static HTML, CSS and JS built into the binary (no build step, nothing fetched
//! from elsewhere, so it works on a field laptop without internet).

use axum::http::header;
use axum::response::IntoResponse;

const INDEX_HTML: &str = include_str!("page/index.html");
const STATION_JS: &str = include_str!("page/station.js");
const STATION_CSS: &str = include_str!("page/station.css");

pub async fn index() -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "text/html; charset=utf-8")],
        INDEX_HTML,
    )
}

pub async fn script() -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "text/javascript; charset=utf-8")],
        STATION_JS,
    )
}

pub async fn style() -> impl IntoResponse {
    (
        [(header::CONTENT_TYPE, "text/css; charset=utf-8")],
        STATION_CSS,
    )
}
