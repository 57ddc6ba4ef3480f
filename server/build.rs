// ale-sys builds ALE (C++) as a static library but leaves the C++ runtime to us.
fn main() {
    println!("cargo:rustc-link-lib=stdc++");
}
