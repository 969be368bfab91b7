//! Campaigns that need both the collectors (`magma-collect`) and the SQL
//! over what they wrote (`magma-query`): above both crates, so that neither
//! depends on the other.

pub mod reproduce;
