//! A small XML element tree (names, attributes, text, children, byte offsets) for the XML mesh
//! readers (VTU, FEBio): untrusted input, so nesting is bounded and every error names the byte offset.

use quick_xml::events::Event;

use crate::io::mesh_formats::text::clip;
use crate::io::mesh_formats::{Location, MeshFormatError};

/// Deepest element nesting accepted (VTU and FEBio files need 5).
const MAX_DEPTH: usize = 64;

/// One XML element.
pub(crate) struct Node {
    pub name: String,
    pub attrs: Vec<(String, String)>,
    pub text: String,
    pub children: Vec<Node>,
    /// Byte offset of the start tag.
    pub pos: u64,
}

impl Node {
    pub fn attr(&self, k: &str) -> Option<&str> {
        self.attrs.iter().find(|(a, _)| a == k).map(|(_, v)| v.as_str())
    }

    pub fn child(&self, name: &str) -> Option<&Node> {
        self.children.iter().find(|c| c.name == name)
    }
}

/// The element tree of `xml`; `cut` says the text was cut before `<AppendedData` (so `VTKFile` is open).
pub(crate) fn parse_tree(xml: &[u8], cut: bool, file: &str) -> Result<Node, MeshFormatError> {
    let mut reader = quick_xml::Reader::from_reader(xml);
    let mut stack: Vec<Node> = Vec::new();
    let mut root: Option<Node> = None;
    let err = |pos: u64, m: String| MeshFormatError::malformed(file, Location::Byte(pos), m);
    loop {
        let pos = reader.buffer_position();
        let ev = reader.read_event().map_err(|e| err(reader.error_position(), format!("XML: {e}")))?;
        match ev {
            Event::Start(e) | Event::Empty(e) if stack.len() >= MAX_DEPTH => {
                let _ = e;
                return Err(err(pos, "elements nested too deeply".into()));
            }
            Event::Start(e) => stack.push(element(&e, pos, file)?),
            Event::Empty(e) => {
                let n = element(&e, pos, file)?;
                match stack.last_mut() {
                    Some(parent) => parent.children.push(n),
                    None => root = Some(n),
                }
            }
            Event::End(_) => {
                let n = stack.pop().ok_or_else(|| err(pos, "closing tag without opening tag".into()))?;
                match stack.last_mut() {
                    Some(parent) => parent.children.push(n),
                    None => root = Some(n),
                }
            }
            Event::Text(t) => {
                if let Some(top) = stack.last_mut() {
                    let s = t.decode().map_err(|e| err(pos, format!("text: {e}")))?;
                    top.text.push_str(&s);
                }
            }
            Event::CData(t) => {
                if let Some(top) = stack.last_mut() {
                    top.text.push_str(&String::from_utf8_lossy(&t));
                }
            }
            Event::GeneralRef(r) => {
                let c = r.resolve_char_ref().map_err(|e| err(pos, format!("entity: {e}")))?;
                let name = String::from_utf8_lossy(&r).into_owned();
                let c = c.or(match name.as_str() {
                    "lt" => Some('<'),
                    "gt" => Some('>'),
                    "amp" => Some('&'),
                    "quot" => Some('"'),
                    "apos" => Some('\''),
                    _ => None,
                });
                let c = c.ok_or_else(|| err(pos, format!("unknown entity &{};", clip(&name))))?;
                if let Some(top) = stack.last_mut() {
                    top.text.push(c);
                }
            }
            Event::Eof => break,
            _ => {}
        }
    }
    if cut && stack.len() == 1 {
        root = stack.pop();
    }
    match (root, stack.last()) {
        (Some(r), None) => Ok(r),
        (_, Some(open)) => Err(err(xml.len() as u64, format!("file ends inside <{}>", clip(&open.name)))),
        (None, None) => Err(err(0, "no XML element".into())),
    }
}

fn element(e: &quick_xml::events::BytesStart, pos: u64, file: &str) -> Result<Node, MeshFormatError> {
    let err = |m: String| MeshFormatError::malformed(file, Location::Byte(pos), m);
    let name = String::from_utf8_lossy(e.name().as_ref()).into_owned();
    let mut attrs = Vec::new();
    for a in e.attributes() {
        let a = a.map_err(|x| err(format!("attribute of <{}>: {x}", clip(&name))))?;
        let k = String::from_utf8_lossy(a.key.as_ref()).into_owned();
        let v = a.unescape_value().map_err(|x| err(format!("attribute {k}: {x}")))?.into_owned();
        attrs.push((k, v));
    }
    Ok(Node { name, attrs, text: String::new(), children: Vec::new(), pos })
}
