//! Who may say and hear what through the fleet's router: Zenoh access control, by the common
//! name on each client's certificate (so it needs mutual TLS: see `--tls-dir`).
//!
//! Everything is denied unless a rule allows it:
//!
//! | subject (certificate name) | may publish, subscribe, hold liveliness tokens, query | and is told of |
//! |---|---|---|
//! | a robot, e.g. `r1` | `fleet/r1/**` only | every subscription declared elsewhere |
//! | a base-station service | `**` | everything |
//!
//! A robot must be told of the base station's subscriptions (`fleet/**`, say): Zenoh sends data
//! towards a subscriber only once it knows of one. Those declarations are names, not data, so a
//! robot learns that the base listens but receives nothing outside its own keys.

use lidarfleet_proto::{keys, RobotId};
use serde_json::{json, Value};

/// Every kind of message Zenoh's access control knows.
const ALL_MESSAGES: [&str; 9] = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
];

/// The `access_control` section of the router's Zenoh configuration for a fleet of `robots`
/// and the base-station services named `base` (their certificates' common names).
pub fn fleet_access_control(robots: &[RobotId], base: &[String]) -> Value {
    let both = ["ingress", "egress"];
    let mut rules = vec![
        json!({
            "id": "told-of-subscriptions",
            "permission": "allow",
            "flows": ["egress"],
            "messages": ["declare_subscriber", "declare_liveliness_subscriber"],
            "key_exprs": ["**"],
        }),
        json!({
            "id": "whole-fleet",
            "permission": "allow",
            "flows": both,
            "messages": ALL_MESSAGES,
            "key_exprs": ["**"],
        }),
    ];
    let mut subjects = Vec::new();
    let mut policies = Vec::new();
    for robot in robots {
        let id = format!("robot-{robot}");
        rules.push(json!({
            "id": id,
            "permission": "allow",
            "flows": both,
            "messages": ALL_MESSAGES,
            "key_exprs": [format!("{}/{robot}/**", keys::ROOT)],
        }));
        subjects.push(json!({ "id": id, "cert_common_names": [robot.as_str()] }));
        policies.push(json!({ "rules": [id, "told-of-subscriptions"], "subjects": [id] }));
    }
    if !base.is_empty() {
        subjects.push(json!({ "id": "base-station", "cert_common_names": base }));
        policies.push(json!({ "rules": ["whole-fleet"], "subjects": ["base-station"] }));
    }
    json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fleet() -> Value {
        let robots = [RobotId::new("r1").unwrap(), RobotId::new("r2").unwrap()];
        fleet_access_control(&robots, &["base".to_string()])
    }

    fn policy_rules<'a>(acl: &'a Value, subject: &str) -> Vec<&'a str> {
        acl["policies"]
            .as_array()
            .unwrap()
            .iter()
            .filter(|p| {
                p["subjects"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .any(|s| s == subject)
            })
            .flat_map(|p| p["rules"].as_array().unwrap())
            .map(|r| r.as_str().unwrap())
            .collect()
    }

    fn rule<'a>(acl: &'a Value, id: &str) -> &'a Value {
        acl["rules"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["id"] == id)
            .unwrap()
    }

    #[test]
    fn a_robot_is_confined_to_its_own_keys() {
        let acl = fleet();
        assert_eq!(acl["default_permission"], "deny");
        let rules = policy_rules(&acl, "robot-r1");
        assert_eq!(rules, ["robot-r1", "told-of-subscriptions"]);
        assert_eq!(rule(&acl, "robot-r1")["key_exprs"], json!(["fleet/r1/**"]));
        // What reaches r1 from elsewhere is declarations only, never data.
        let told = rule(&acl, "told-of-subscriptions");
        assert_eq!(told["flows"], json!(["egress"]));
        assert!(!told["messages"]
            .as_array()
            .unwrap()
            .iter()
            .any(|m| m == "put"));
    }

    #[test]
    fn the_base_station_reads_the_whole_fleet() {
        let acl = fleet();
        assert_eq!(policy_rules(&acl, "base-station"), ["whole-fleet"]);
        let subject = acl["subjects"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s["id"] == "base-station")
            .unwrap();
        assert_eq!(subject["cert_common_names"], json!(["base"]));
    }

    #[test]
    fn zenoh_accepts_the_section() {
        let mut config = zenoh::Config::default();
        config
            .insert_json5("access_control", &fleet().to_string())
            .unwrap();
    }
}
