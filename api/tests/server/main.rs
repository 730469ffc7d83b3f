//! The HTTP server end to end, in one test binary (each binary links DataFusion and the whole
//! server, ~270 MB in a debug build, so one instead of three saves the disk and two links):
//! every endpoint and every kind of bad input (`endpoints`), the server's bounds (`limits`),
//! and the web page in headless Chromium (`page`). `common` writes the store and runs the
//! server and a raw HTTP client.

mod common;
mod endpoints;
mod limits;
mod page;
