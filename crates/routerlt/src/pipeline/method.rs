//! Method names (DESIGN §5): `vla@K`, `oracle-self-route`, `oracle-rlt`, `routerlt`, `routerlt-image-only`,
//! `full-trajectory-rl`, and ours beyond the paper, `routerlt-relabel`. The same names are used by `--method`,
//! reports and plots.

use std::fmt;
use std::str::FromStr;

/// An evaluated method of the paper's Table II.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Method {
    /// The generalist alone, replanning every K steps (C_VLA = K).
    Vla(usize),
    /// Privileged boundaries, but the generalist keeps control inside them (replans at each boundary).
    OracleSelfRoute,
    /// Privileged boundaries hand control to the trained specialists.
    OracleRlt,
    /// The learned router on z_t (image + language).
    RouterLt,
    /// The learned router refitted on labels from its own deployed rollouts (`train router --relabel-rounds N`,
    /// `RUN/router-relabel`; beyond the paper).
    RouterLtRelabel,
    /// The learned router with an image-only RL-token encoder (ablation).
    RouterLtImageOnly,
    /// One specialist over the whole trajectory, trained on the task reward, no router (ablation).
    FullTrajectoryRl,
}

impl Method {
    /// Table II order.
    pub fn table_order() -> Vec<Method> {
        vec![
            Method::Vla(5),
            Method::Vla(10),
            Method::OracleSelfRoute,
            Method::OracleRlt,
            Method::RouterLt,
            Method::RouterLtRelabel,
            Method::RouterLtImageOnly,
            Method::FullTrajectoryRl,
        ]
    }

    /// Human label as in the paper's table.
    pub fn label(self) -> String {
        match self {
            Method::Vla(k) => format!("VLA@{k}"),
            Method::OracleSelfRoute => "Oracle self-route".into(),
            Method::OracleRlt => "Oracle-routed RLT".into(),
            Method::RouterLt => "RouteRLT (image + language)".into(),
            Method::RouterLtRelabel => "RouteRLT, relabelled routing labels (ours)".into(),
            Method::RouterLtImageOnly => "RouteRLT (image only)".into(),
            Method::FullTrajectoryRl => "Full-trajectory RL specialist".into(),
        }
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Method::Vla(k) => write!(f, "vla@{k}"),
            Method::OracleSelfRoute => f.write_str("oracle-self-route"),
            Method::OracleRlt => f.write_str("oracle-rlt"),
            Method::RouterLt => f.write_str("routerlt"),
            Method::RouterLtRelabel => f.write_str("routerlt-relabel"),
            Method::RouterLtImageOnly => f.write_str("routerlt-image-only"),
            Method::FullTrajectoryRl => f.write_str("full-trajectory-rl"),
        }
    }
}

/// A string that is not a method name.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum MethodError {
    /// `vla@K` whose K is not a positive integer.
    #[error("bad method {0:?}: vla@K needs a positive integer K")]
    BadK(String),
    /// None of the names.
    #[error(
        "unknown method {0:?}; known: vla@K, oracle-self-route, oracle-rlt, routerlt, routerlt-relabel, \
         routerlt-image-only, full-trajectory-rl"
    )]
    Unknown(String),
}

impl FromStr for Method {
    type Err = MethodError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        if let Some(k) = s.strip_prefix("vla@") {
            return match k.parse::<usize>() {
                Ok(k) if k >= 1 => Ok(Method::Vla(k)),
                _ => Err(MethodError::BadK(s.to_string())),
            };
        }
        match s {
            "oracle-self-route" => Ok(Method::OracleSelfRoute),
            "oracle-rlt" => Ok(Method::OracleRlt),
            "routerlt" => Ok(Method::RouterLt),
            "routerlt-relabel" => Ok(Method::RouterLtRelabel),
            "routerlt-image-only" => Ok(Method::RouterLtImageOnly),
            "full-trajectory-rl" => Ok(Method::FullTrajectoryRl),
            _ => Err(MethodError::Unknown(s.to_string())),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for m in Method::table_order() {
            assert_eq!(m.to_string().parse::<Method>().unwrap(), m);
        }
        assert_eq!("vla@3".parse::<Method>().unwrap(), Method::Vla(3));
        assert_eq!("vla@0".parse::<Method>(), Err(MethodError::BadK("vla@0".into())));
        assert!(matches!("rlt".parse::<Method>(), Err(MethodError::Unknown(m)) if m == "rlt"));
        assert!("rlt".parse::<Method>().unwrap_err().to_string().contains("known: vla@K"));
    }
}
