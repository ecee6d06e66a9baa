//! The deployment files say what the server understands: the ConfigMap's
//! TOML loads as a `ServerConfig` (unknown keys are errors), and every
//! `PLACEMAP_*` variable the Dockerfile, the manifests and the compose file
//! set is one the server reads. (`.ci/deploy-check` lints them.)

use std::path::PathBuf;

fn file(p: &str) -> String {
    std::fs::read_to_string(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(p)).unwrap()
}

/// The TOML in a manifest's `placemap.toml: |`, as a `ServerConfig`.
fn configmap_config(path: &str) -> placemap::server::ServerConfig {
    let yaml = file(path);
    let start = yaml.find("placemap.toml: |").unwrap();
    let body: Vec<&str> = yaml[start..]
        .lines()
        .skip(1)
        .take_while(|l| l.is_empty() || l.starts_with("    "))
        .map(|l| l.strip_prefix("    ").unwrap_or(l))
        .collect();
    let dir = tempfile::tempdir().unwrap();
    let toml = dir.path().join("placemap.toml");
    std::fs::write(&toml, body.join("\n")).unwrap();
    placemap::server::ServerConfig::load(Some(&toml), |_| None).unwrap()
}

#[test]
fn the_configmap_toml_is_a_server_config() {
    let c = configmap_config("deploy/k8s/configmap.yaml");
    assert_eq!(c.data, PathBuf::from("/data"));
    assert_eq!(c.rest_addr.port(), 8080);
    assert_eq!(c.grpc_addr.port(), 50051);
}

#[test]
fn the_replicated_configmap_is_a_server_config_over_postgres() {
    let c = configmap_config("deploy/k8s/replicated/deployment.yaml");
    assert_eq!(c.store.cache_mib, 1024);
    assert_eq!(c.rest_addr.port(), 8080);
    // the URL is the Secret's, through the environment
    let env = file("deploy/k8s/replicated/deployment.yaml");
    assert!(env.contains("name: PLACEMAP_STORE\n"));
}

#[test]
fn every_placemap_variable_set_is_read() {
    for f in [
        "Dockerfile",
        "deploy/k8s/replicated/deployment.yaml",
        "deploy/compose-replicated.yml",
        "deploy/k8s/statefulset.yaml",
        "deploy/docker-compose.yml",
        "deploy/placemap.service",
    ] {
        let text = file(f);
        let mut rest = text.as_str();
        while let Some(i) = rest.find("PLACEMAP_") {
            let name: String = rest[i..]
                .chars()
                .take_while(|c| c.is_ascii_uppercase() || *c == '_')
                .collect();
            assert!(
                placemap::server::ENV_KEYS.contains(&name.as_str()),
                "{f} sets {name}, which the server does not read"
            );
            rest = &rest[i + name.len()..];
        }
    }
}
