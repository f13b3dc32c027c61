//! Importers of real datasets into quarry stores: a generic CSV, Oxford RobotCar, Pittsburgh
//! (NetVLAD `.mat` files), COLD Freiburg and the field's common VPR layout. Each reads its dataset's own layout, reports what it
//! read, kept and skipped (and why), and writes through the same resumable store builder.
//!
//! # Layout
//! - [`pipeline`]: the shared part: load, resize, encode in parallel, append in order, report.
//! - [`csv_import`], [`robotcar`], [`pittsburgh`], [`cold`], [`nordland`], [`vpr`] (the field's
//!   `images/{train,val,test}/{database,queries}/@...@.jpg` layout): one module per dataset layout.
//! - [`regions`]: place-separated splits (a test region, a buffer) for every importer.
//! - [`mat`]: a reader for MATLAB v5 `.mat` files (plain and compressed), enough for `dbStruct`.
//! - [`bayer`]: GBRG demosaicing of RobotCar's raw stereo images.

pub mod bayer;
pub mod cold;
pub mod csv_import;
pub mod mat;
pub mod nordland;
pub mod pipeline;
pub mod pittsburgh;
pub mod regions;
pub mod robotcar;
pub mod vpr;

pub use pipeline::{ImportError, ImportItem, ImportOptions, ImportReport};
